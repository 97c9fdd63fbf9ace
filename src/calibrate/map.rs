//! Step 7: the channel map at the nominal focus — bead positions averaged over the planes near focus after
//! removing each channel's common translation, the map model chosen among the piecewise-affine map over their
//! Delaunay triangulation and smooth global maps by leave-one-out cross-validation
//! ([`crate::profile::map_model::choose`]), with re-localisation and leave-one-out residuals; and the
//! per-plane maps of the dense depth-map mode.

use rayon::prelude::*;

use crate::calibrate::focus::Shifts;
use crate::calibrate::{failed, CalibrateError, Fits};
use crate::profile::channel_map::{summarize_loo, PiecewiseAffine, PiecewiseParts};
use crate::profile::map_model::{self, CandidateScore, ChannelMap};
use crate::profile::smooth_map::SmoothMapParts;

/// The channel map at the nominal focus and its residuals.
pub(super) struct FocusMap {
    /// Channel-1 px → channel-2 px at the nominal focus (the chosen model).
    pub(super) map: ChannelMap,
    /// The piecewise-affine map of the same fiducials (always stored in the profile).
    pub(super) piecewise: PiecewiseAffine,
    /// The stored form of the chosen map when it is smooth.
    pub(super) smooth: Option<SmoothMapParts>,
    /// Every candidate's leave-one-out scores (px).
    pub(super) candidates: Vec<CandidateScore>,
    /// RMS leave-one-out residual of the chosen map on beads on the hull of the others (px).
    pub(super) loo_hull_rms_px: f64,
    /// The fiducials: per bead, its channel-1 and channel-2 positions at the nominal focus (px).
    pub(super) fiducials: Vec<[(f64, f64); 2]>,
    /// Per fiducial: its bead index in the fits, the chosen map's leave-one-out error (px) and whether it is
    /// inside the others' hull, and the global affine's leave-one-out error (px).
    pub(super) bead_loo: Vec<(usize, f64, bool, Option<f64>)>,
    /// RMS leave-one-out residual of the chosen map on beads inside the hull of the others (px).
    pub(super) loo_rms_px: f64,
    /// RMS leave-one-out residual of the global affine on the same beads (px).
    pub(super) affine_loo_rms_px: f64,
    /// RMS re-localisation residual of the map over the averaged planes (nm).
    pub(super) residual_nm: f64,
}

/// The channel map at plane `k_f` (the nominal focus) from the beads' positions averaged over the planes
/// within `average_nm` of it (`z`: plane depths, nm; `shifts`: each channel's common translation; `pix`: pixel
/// size, nm).
///
/// # Errors
/// Fewer than 3 beads with positions at the focus in both channels, map fitting errors.
pub(super) fn focus_map(
    fits: &[Fits; 2],
    shifts: &[Shifts; 2],
    z: &[f64],
    k_f: usize,
    average_nm: f64,
    pix: f64,
) -> Result<FocusMap, CalibrateError> {
    let np = z.len();
    let avg_planes: Vec<usize> = (0..np)
        .filter(|&k| (z[k] - z[k_f]).abs() <= average_nm + 1e-9)
        .collect();
    let pos_at_focus = |c: usize, i: usize| -> Option<(f64, f64)> {
        let sf = shifts[c][k_f]?;
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
        for &k in &avg_planes {
            if let (Some(b), Some(s)) = (fits[c][i][k], shifts[c][k]) {
                sx += b.x - s.0 + sf.0;
                sy += b.y - s.1 + sf.1;
                n += 1;
            }
        }
        if n * 2 >= avg_planes.len().max(1) {
            Some((sx / n as f64, sy / n as f64))
        } else {
            None
        }
    };
    let mut p1f = Vec::new();
    let mut p2f = Vec::new();
    let mut fid_idx = Vec::new();
    for i in 0..fits[0].len() {
        if let (Some(a), Some(b)) = (pos_at_focus(0, i), pos_at_focus(1, i)) {
            p1f.push(a);
            p2f.push(b);
            fid_idx.push(i);
        }
    }
    if p1f.len() < 3 {
        return failed("fewer than 3 beads at the nominal focus for the channel map");
    }
    let choice = map_model::choose(&p1f, &p2f)
        .map_err(|e| CalibrateError::Failed(format!("channel map: {e}")))?;
    // Interior beads (inside the hull of the others) and hull beads apart; the affine on the same interior
    // beads as the chosen map.
    let interior: Vec<Option<f64>> = choice
        .loo
        .iter()
        .map(|&(e, inside)| inside.then_some(e))
        .collect();
    let hull: Vec<Option<f64>> = choice
        .loo
        .iter()
        .map(|&(e, inside)| (!inside).then_some(e))
        .collect();
    let aloo_same: Vec<Option<f64>> = choice
        .affine_loo
        .iter()
        .zip(&interior)
        .map(|(a, p)| if p.is_some() { *a } else { None })
        .collect();
    let loo_s = summarize_loo(&interior);
    let hull_s = summarize_loo(&hull);
    let aloo_s = summarize_loo(&aloo_same);
    let bead_loo = fid_idx
        .iter()
        .zip(&choice.loo)
        .zip(&choice.affine_loo)
        .map(|((&i, &(e, inside)), &a)| (i, e, inside, a))
        .collect();
    let map = choice.map;
    // Per-plane re-localisation residual of the map.
    let mut rs = Vec::new();
    for &i in &fid_idx {
        for &k in &avg_planes {
            if let (Some(a), Some(b), Some(s1), Some(s2), Some(f1s), Some(f2s)) = (
                fits[0][i][k],
                fits[1][i][k],
                shifts[0][k],
                shifts[1][k],
                shifts[0][k_f],
                shifts[1][k_f],
            ) {
                let m = map.apply(a.x - s1.0 + f1s.0, a.y - s1.1 + f1s.1);
                let (ex, ey) = (m.x - (b.x - s2.0 + f2s.0), m.y - (b.y - s2.1 + f2s.1));
                rs.push(ex * ex + ey * ey);
            }
        }
    }
    let residual_nm = (rs.iter().sum::<f64>() / rs.len().max(1) as f64).sqrt() * pix;
    Ok(FocusMap {
        map,
        piecewise: choice.piecewise,
        smooth: choice.smooth_parts,
        candidates: choice.scores,
        loo_hull_rms_px: hull_s.rms,
        fiducials: p1f.into_iter().zip(p2f).map(|(a, b)| [a, b]).collect(),
        bead_loo,
        loo_rms_px: loo_s.rms,
        affine_loo_rms_px: aloo_s.rms,
        residual_nm,
    })
}

/// The piecewise-affine map of every one of the `np` planes from the beads fitted there in both channels
/// (`None` where it cannot be fitted).
pub(super) fn plane_maps(fits: &[Fits; 2], np: usize) -> Vec<Option<PiecewiseParts>> {
    (0..np)
        .into_par_iter()
        .map(|k| {
            let mut a = Vec::new();
            let mut b = Vec::new();
            for i in 0..fits[0].len() {
                if let (Some(p), Some(q)) = (fits[0][i][k], fits[1][i][k]) {
                    a.push((p.x, p.y));
                    b.push((q.x, q.y));
                }
            }
            PiecewiseAffine::fit(&a, &b).ok().map(|m| m.to_parts())
        })
        .collect()
}
