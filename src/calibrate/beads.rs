//! Steps 1–2: the stack in photoelectrons per channel, the PSF window, and the beads of the middle plane —
//! a matched filter with the setup's model PSF, candidates above threshold, pairing across the channels
//! without prior knowledge, and the edge, isolation and aggregate filters.

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;

use crate::calibrate::stats::median;
use crate::calibrate::{failed, input, CalibrateError, CalibrateParams};
use crate::instrument::camera::Camera;
use crate::instrument::psf::{Deriv, PsfModel};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::pupil_from_setup;
use crate::localize::deconvolve::Wiener;
use crate::localize::detect::{self, Candidate, DetectParams};
use crate::localize::pair::{estimate_affine, EstimateOptions};
use crate::util::geometry::Rect;

/// Step 1: every plane of `frames` (ADU, full frames) in photoelectrons, cut into the channel regions `rects`;
/// indexed `[channel][plane]`.
///
/// # Errors
/// Non-finite pixels, camera errors.
pub(super) fn to_channels(
    camera: &Camera,
    frames: &[Array2<f32>],
    rects: &[Rect; 2],
) -> Result<Vec<Vec<Array2<f32>>>, CalibrateError> {
    (0..2)
        .map(|c| {
            frames
                .par_iter()
                .map(|f| to_channel(camera, f.view(), &rects[c]))
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<Vec<_>, _>>()
}

/// Photoelectrons of one channel region of a frame.
fn to_channel(
    camera: &Camera,
    frame: ArrayView2<f32>,
    r: &Rect,
) -> Result<Array2<f32>, CalibrateError> {
    if frame.iter().any(|v| !v.is_finite()) {
        return input("the stack contains non-finite pixel values");
    }
    let mut e = Array2::<f32>::zeros(frame.dim());
    camera
        .to_photoelectrons_into(frame, e.view_mut())
        .map_err(|err| CalibrateError::Input(format!("camera: {err}")))?;
    Ok(Array2::from_shape_fn((r.height, r.width), |(i, j)| {
        e[(r.y + i, r.x + j)]
    }))
}

/// Side (px, odd) of the PSF windows: `params.psf_window_px`, or else the model PSF's extent at focus, at most
/// half the smaller channel side `channel_px`.
///
/// # Errors
/// A window asked for that is even or below 9 px; setup optics the PSF model rejects.
pub(super) fn psf_window(
    setup: &Setup,
    params: &CalibrateParams,
    channel_px: usize,
) -> Result<usize, CalibrateError> {
    match params.psf_window_px {
        Some(w) if w >= 9 && w % 2 == 1 => Ok(w),
        Some(w) => input(format!("--psf-window-px must be odd and ≥ 9, got {w}")),
        None => {
            let m = PsfModel::new(&pupil_from_setup(setup), setup.pixel_size_nm, -1.0, 1.0, 0)
                .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
            let w = model_extent_px(&m).min(channel_px / 2);
            Ok(w | 1)
        }
    }
}

/// Side (px) of the square containing the model PSF's ray bounds at focus plus margin.
fn model_extent_px(m: &PsfModel) -> usize {
    let mut s = m.scratch();
    let spec = m.spectrum(0.0, false, &mut s);
    // Smallest centred square holding 90 % of the energy.
    let n = m.domain_px();
    let p = m.pixel_nm();
    let (cx, cy) = m.centre_offset_nm();
    let c = n as f64 * p;
    let roi = Rect {
        x: 0,
        y: 0,
        width: 2 * n,
        height: 2 * n,
    };
    let mut buf = vec![0.0; 4 * n * n];
    let (xe, ye) = (c - cx, c - cy);
    if m.render_roi(&spec, xe, ye, &roi, Deriv::Value, &mut s, &mut buf)
        .is_err()
    {
        return 31;
    }
    let (pc, pr) = (n as i64, n as i64);
    for half in 4..n as i64 {
        let mut e = 0.0;
        for r in (pr - half).max(0)..(pr + half).min(2 * n as i64) {
            for cc in (pc - half).max(0)..(pc + half).min(2 * n as i64) {
                e += buf[r as usize * 2 * n + cc as usize];
            }
        }
        if e >= 0.9 {
            return (2 * half + 1) as usize;
        }
    }
    n
}

/// The model PSF in a `window × window` array with its ray box centred, and the origin (row, col) px of the
/// emitter inside it.
fn model_template(m: &PsfModel, defocus_nm: f64, window: usize) -> (Array2<f32>, (f64, f64)) {
    let mut s = m.scratch();
    let spec = m.spectrum(defocus_nm, false, &mut s);
    let p = m.pixel_nm();
    let (cx, cy) = m.centre_offset_nm();
    let half = window as f64 * p / 2.0;
    // Emitter such that (emitter + centre offset) is the window centre; keep it inside the window.
    let xe = (half - cx).clamp(0.5 * p, window as f64 * p - 0.5 * p);
    let ye = (half - cy).clamp(0.5 * p, window as f64 * p - 0.5 * p);
    let roi = Rect {
        x: 0,
        y: 0,
        width: window,
        height: window,
    };
    let mut buf = vec![0.0; window * window];
    let _ = m.render_roi(&spec, xe, ye, &roi, Deriv::Value, &mut s, &mut buf);
    let arr = Array2::from_shape_fn((window, window), |(r, c)| buf[r * window + c] as f32);
    (arr, (ye / p, xe / p))
}

/// The beads the calibration uses and what the filters removed.
pub(super) struct Beads {
    /// Position (x, y px in the channel region, centre of first pixel 0.5) in each channel, per bead.
    pub(super) positions: Vec<[(f64, f64); 2]>,
    /// Candidates found in the middle plane, per channel.
    pub(super) detected: [usize; 2],
    /// Candidates paired across the channels.
    pub(super) paired: usize,
    /// Pairs rejected: too close to the edge.
    pub(super) rejected_edge: usize,
    /// Pairs rejected: a paired neighbour closer than the isolation distance.
    pub(super) rejected_neighbour: usize,
    /// Pairs rejected: too bright (aggregates).
    pub(super) rejected_aggregate: usize,
}

/// Step 2: the beads of the middle plane of `chans` (`[channel][plane]`, photoelectrons, `channel_px` =
/// (width, height)) with PSF windows of side `window`; `z` the plane depths, `z_range` their extent (nm).
///
/// # Errors
/// Setup optics the PSF model rejects; fewer than 3 candidates in a channel, no pairing, fewer than 3 beads
/// left by the filters.
pub(super) fn find_beads(
    setup: &Setup,
    chans: &[Vec<Array2<f32>>],
    z: &[f64],
    z_range: (f64, f64),
    channel_px: (usize, usize),
    window: usize,
    params: &CalibrateParams,
) -> Result<Beads, CalibrateError> {
    let k_mid = z.len() / 2;
    let cands = matched_filter_candidates(setup, chans, z, z_range, channel_px, window, params)?;
    let detected = [cands[0].len(), cands[1].len()];
    if cands[0].len() < 3 || cands[1].len() < 3 {
        return failed(format!(
            "no beads found in the middle plane (z = {:.0} nm): {} and {} candidates in the two channels",
            z[k_mid], cands[0].len(), cands[1].len()
        ));
    }
    let pts: Vec<Vec<(f64, f64)>> = cands
        .iter()
        .map(|v| v.iter().map(|c| (c.x_px, c.y_px)).collect())
        .collect();
    let eo = EstimateOptions {
        min_pairs: 3,
        ..EstimateOptions::default()
    };
    let (_coarse, pairing) = estimate_affine(&pts[0], &pts[1], &eo).map_err(|e| {
        CalibrateError::Failed(format!("could not pair beads across channels: {e}"))
    })?;
    let paired = pairing.pairs.len();
    let sums: Vec<f64> = pairing
        .pairs
        .iter()
        .map(|&(a, _)| cands[0][a].sum as f64)
        .collect();
    let (positions, [rej_edge, rej_nb, rej_agg]) =
        select_beads(&pairing.pairs, &pts, &sums, channel_px, params);
    if positions.len() < 3 {
        return failed(format!(
            "only {} usable beads after filtering ({} paired; {rej_edge} at the edge, {rej_nb} crowded, \
             {rej_agg} aggregates)",
            positions.len(),
            paired
        ));
    }
    Ok(Beads {
        positions,
        detected,
        paired,
        rejected_edge: rej_edge,
        rejected_neighbour: rej_nb,
        rejected_aggregate: rej_agg,
    })
}

/// Candidates of the middle plane in each channel: the plane filtered with the model PSF at its depth (a
/// Wiener filter with a large NSR), local maxima above `params.threshold_sigma`, side lobes dropped.
fn matched_filter_candidates(
    setup: &Setup,
    chans: &[Vec<Array2<f32>>],
    z: &[f64],
    (z_lo, z_hi): (f64, f64),
    (cw, ch): (usize, usize),
    window: usize,
    params: &CalibrateParams,
) -> Result<Vec<Vec<Candidate>>, CalibrateError> {
    let k_mid = z.len() / 2;
    let base = pupil_from_setup(setup);
    let pix = setup.pixel_size_nm;
    let offsets = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let mut templates = Vec::new();
    for c in 0..2 {
        let m = PsfModel::new(&base, pix, z_lo - offsets[c], z_hi - offsets[c], 0)
            .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
        templates.push(model_template(&m, z[k_mid] - offsets[c], window));
    }
    let mut cands: Vec<Vec<Candidate>> = Vec::new();
    for c in 0..2 {
        let (tpl, origin) = &templates[c];
        let mut w = Wiener::new(ch, cw, tpl.view(), *origin, 0.005)
            .map_err(|e| CalibrateError::Failed(format!("matched filter: {e}")))?;
        let mut out = Array2::<f32>::zeros((ch, cw));
        w.apply_into(chans[c][k_mid].view(), out.view_mut())
            .map_err(|e| CalibrateError::Failed(format!("matched filter: {e}")))?;
        let dp = DetectParams {
            threshold_sigma: params.threshold_sigma,
            min_separation_px: 3,
            centroid_radius_px: 2,
            border_px: 2,
            min_noise: 0.0,
        };
        let mut v = detect::candidates(out.view(), &dp);
        // The cubic PSF's side lobes survive the matched filter as weaker peaks: keep candidates within a
        // factor 5 of the brightest (calibration beads have similar brightness; aggregates are at most a few ×).
        let top = v.iter().map(|c| c.peak).fold(0.0f32, f32::max);
        v.retain(|c| c.peak >= 0.3 * top);
        cands.push(v);
    }
    Ok(cands)
}

/// The filters of step 2 over the paired candidates (`pairs` index `pts[0]`, `pts[1]`; `sums` their
/// channel-1 brightness): edge, isolation (against the other paired beads: unpaired candidates are mostly
/// side lobes of the cubic PSF) and aggregates. Returns the kept positions and the rejections (edge,
/// neighbour, aggregate).
fn select_beads(
    pairs: &[(usize, usize)],
    pts: &[Vec<(f64, f64)>],
    sums: &[f64],
    (cw, ch): (usize, usize),
    params: &CalibrateParams,
) -> (Vec<[(f64, f64); 2]>, [usize; 3]) {
    let half_fit = (params.fit_window_px / 2 + 2) as f64;
    let med_sum = median(sums);
    let (mut rej_edge, mut rej_nb, mut rej_agg) = (0, 0, 0);
    let mut beads: Vec<[(f64, f64); 2]> = Vec::new();
    for (i, &(a, b)) in pairs.iter().enumerate() {
        let p = [pts[0][a], pts[1][b]];
        let near_edge = p.iter().any(|&(x, y)| {
            x < half_fit || y < half_fit || x > cw as f64 - half_fit || y > ch as f64 - half_fit
        });
        if near_edge {
            rej_edge += 1;
            continue;
        }
        let crowded = pairs.iter().any(|&(a2, b2)| {
            a2 != a
                && ((pts[0][a2].0 - p[0].0).hypot(pts[0][a2].1 - p[0].1) < params.isolation_px
                    || (pts[1][b2].0 - p[1].0).hypot(pts[1][b2].1 - p[1].1) < params.isolation_px)
        });
        if crowded {
            rej_nb += 1;
            continue;
        }
        if med_sum > 0.0 && sums[i] > params.aggregate_factor * med_sum {
            rej_agg += 1;
            continue;
        }
        beads.push(p);
    }
    (beads, [rej_edge, rej_nb, rej_agg])
}

/// Smallest distance (px) between two beads in either channel (∞ for fewer than two beads).
pub(super) fn min_bead_spacing_px(beads: &[[(f64, f64); 2]]) -> f64 {
    let mut d = f64::INFINITY;
    for (i, a) in beads.iter().enumerate() {
        for b in &beads[i + 1..] {
            for c in 0..2 {
                d = d.min((a[c].0 - b[c].0).hypot(a[c].1 - b[c].1));
            }
        }
    }
    d
}
