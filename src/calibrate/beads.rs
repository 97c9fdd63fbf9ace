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
use crate::localize::fold_peak_envelope;
use crate::localize::pair::{estimate_affine, EstimateOptions};
use crate::profile::beads::{BeadEntry, BeadStatus};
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
    /// Every pair and what the filters decided (the later steps fill in the rest).
    pub(super) ledger: Vec<BeadEntry>,
    /// For each of `positions`, its entry in `ledger`.
    pub(super) ledger_of: Vec<usize>,
    /// Linear part (row-major 2×2) of the coarse channel-1 → channel-2 map of the pairing.
    pub(super) linear: [[f64; 2]; 2],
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
    let (coarse, pairing) = estimate_affine(&pts[0], &pts[1], &eo).map_err(|e| {
        CalibrateError::Failed(format!("could not pair beads across channels: {e}"))
    })?;
    let paired = pairing.pairs.len();
    let sums: Vec<f64> = pairing
        .pairs
        .iter()
        .map(|&(a, _)| cands[0][a].sum as f64)
        .collect();
    let ledger = select_beads(&pairing.pairs, &pts, &sums, channel_px, params);
    let ledger_of: Vec<usize> = (0..ledger.len())
        .filter(|&i| ledger[i].status == BeadStatus::Used)
        .collect();
    let positions: Vec<[(f64, f64); 2]> = ledger_of
        .iter()
        .map(|&i| {
            let b = &ledger[i];
            [(b.p1_px[0], b.p1_px[1]), (b.p2_px[0], b.p2_px[1])]
        })
        .collect();
    let count = |st: BeadStatus| ledger.iter().filter(|b| b.status == st).count();
    let (rej_edge, rej_nb, rej_agg) = (
        count(BeadStatus::Edge),
        count(BeadStatus::Crowded),
        count(BeadStatus::Aggregate),
    );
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
        ledger,
        ledger_of,
        linear: [
            [coarse.m[0][0], coarse.m[0][1]],
            [coarse.m[1][0], coarse.m[1][1]],
        ],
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
    let mut models = Vec::new();
    for c in 0..2 {
        let m = PsfModel::new(&base, pix, z_lo - offsets[c], z_hi - offsets[c], 0)
            .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
        templates.push(model_template(&m, z[k_mid] - offsets[c], window));
        models.push(m);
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
        // The cubic PSF's side lobes survive the matched filter as weaker peaks: drop candidates inside a
        // brighter candidate's lobe envelope (before pairing and the isolation test, so that a bead is
        // neither paired with nor rejected for its own lobes).
        let env = LobeEnvelope::new(&mut w, &models[c], z[k_mid] - offsets[c], (ch, cw))?;
        drop_lobes(&mut v, &env);
        cands.push(v);
    }
    Ok(cands)
}

/// A candidate is a side lobe of a brighter one when its peak above background is at most this factor ×
/// the lobe envelope at its offset × the brighter one's peak (the factor leaves room for noise and for
/// beads a little brighter than the template's shape predicts; as localisation's default ghost margin).
const LOBE_MARGIN: f64 = 1.5;

/// Sub-pixel positions (x, y; fractions of a pixel) of the model bead the lobe envelope is the largest over.
const LOBE_PHASES: [(f64, f64); 4] = [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)];

/// Pixels by which the lobe envelope is dilated: a bead's response differs from the template's at
/// positions between the model's and, in channel 2, by the relay's small rotation and scale.
const LOBE_DILATE_PX: usize = 1;

/// The matched filter's response to one isolated bead relative to its peak, on a grid of offsets (rows,
/// cols) from the peak: how bright a side lobe of a bead can be.
struct LobeEnvelope {
    /// Half side of the grid (px): offsets −half…half.
    half: i64,
    /// `(2·half+1)²` values, row-major, zero offset in the middle.
    values: Vec<f32>,
}

impl LobeEnvelope {
    /// The filter `w` (planned for `(rows, cols)` channel images) applied to the model PSF `m` at
    /// `defocus_nm`, whole (a bead's light reaches far beyond the template window, and that light makes
    /// lobes too), alone in a channel image at [`LOBE_PHASES`] sub-pixel positions; the positive response
    /// over its peak, the largest over the positions, dilated by [`LOBE_DILATE_PX`].
    fn new(
        w: &mut Wiener,
        m: &PsfModel,
        defocus_nm: f64,
        (rows, cols): (usize, usize),
    ) -> Result<Self, CalibrateError> {
        let mut s = m.scratch();
        let spec = m.spectrum(defocus_nm, false, &mut s);
        let p = m.pixel_nm();
        let roi = Rect {
            x: 0,
            y: 0,
            width: cols,
            height: rows,
        };
        let half = (rows.min(cols) / 2) as i64;
        let side = (2 * half + 1) as usize;
        let mut raw = vec![0.0f32; side * side];
        let mut buf = vec![0.0; rows * cols];
        let mut img = Array2::<f32>::zeros((rows, cols));
        let mut out = Array2::<f32>::zeros((rows, cols));
        for &(fx, fy) in &LOBE_PHASES {
            // The emitter near the middle, placed so that its light (offset by the ray-box centre) stays in
            // the image.
            let (cx, cy) = m.centre_offset_nm();
            let xe = ((0.5 * cols as f64 - cx / p).floor() + fx) * p;
            let ye = ((0.5 * rows as f64 - cy / p).floor() + fy) * p;
            m.render_roi(&spec, xe, ye, &roi, Deriv::Value, &mut s, &mut buf)
                .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
            for (o, &v) in img.iter_mut().zip(&buf) {
                *o = v as f32;
            }
            w.apply_into(img.view(), out.view_mut())
                .map_err(|e| CalibrateError::Failed(format!("matched filter: {e}")))?;
            // `raw` starts at 0, so it stays ≥ 0.
            fold_peak_envelope(&out, half, &mut raw);
        }
        let d = LOBE_DILATE_PX as i64;
        let mut values = vec![0.0f32; side * side];
        for r in 0..side as i64 {
            for c in 0..side as i64 {
                let mut m = 0.0f32;
                for rr in (r - d).max(0)..=(r + d).min(side as i64 - 1) {
                    for cc in (c - d).max(0)..=(c + d).min(side as i64 - 1) {
                        m = m.max(raw[rr as usize * side + cc as usize]);
                    }
                }
                values[r as usize * side + c as usize] = m;
            }
        }
        Ok(Self { half, values })
    }

    /// Envelope at offset `(dr, dc)` px; 0 outside the grid.
    fn at(&self, dr: i64, dc: i64) -> f64 {
        if dr.abs() > self.half || dc.abs() > self.half {
            return 0.0;
        }
        let side = 2 * self.half + 1;
        f64::from(self.values[((dr + self.half) * side + dc + self.half) as usize])
    }
}

/// Remove the candidates of `v` inside a brighter candidate's lobe envelope `env` ([`LOBE_MARGIN`]). The
/// zero offset is the main lobe itself and is not a side lobe.
fn drop_lobes(v: &mut Vec<Candidate>, env: &LobeEnvelope) {
    let n = v.len();
    let height = |c: &Candidate| f64::from(c.peak - c.background);
    let keep: Vec<bool> = (0..n)
        .map(|i| {
            let hi = height(&v[i]);
            !(0..n).any(|j| {
                let hj = height(&v[j]);
                let (dr, dc) = (
                    v[i].row as i64 - v[j].row as i64,
                    v[i].col as i64 - v[j].col as i64,
                );
                i != j && hj > hi && hi <= LOBE_MARGIN * env.at(dr, dc) * hj
            })
        })
        .collect();
    let mut k = 0;
    v.retain(|_| {
        k += 1;
        keep[k - 1]
    });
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
) -> Vec<BeadEntry> {
    let half_fit = (params.fit_window_px / 2 + 2) as f64;
    let med_sum = median(sums);
    pairs
        .iter()
        .enumerate()
        .map(|(i, &(a, b))| {
            let p = [pts[0][a], pts[1][b]];
            let near_edge = p.iter().any(|&(x, y)| {
                x < half_fit || y < half_fit || x > cw as f64 - half_fit || y > ch as f64 - half_fit
            });
            let crowded = || {
                pairs.iter().any(|&(a2, b2)| {
                    a2 != a
                        && ((pts[0][a2].0 - p[0].0).hypot(pts[0][a2].1 - p[0].1)
                            < params.isolation_px
                            || (pts[1][b2].0 - p[1].0).hypot(pts[1][b2].1 - p[1].1)
                                < params.isolation_px)
                })
            };
            let status = if near_edge {
                BeadStatus::Edge
            } else if crowded() {
                BeadStatus::Crowded
            } else if med_sum > 0.0 && sums[i] > params.aggregate_factor * med_sum {
                BeadStatus::Aggregate
            } else {
                BeadStatus::Used
            };
            BeadEntry::found(status, p[0], p[1])
        })
        .collect()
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
