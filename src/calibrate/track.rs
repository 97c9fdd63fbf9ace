//! Steps 4 and 6: every plane deconvolved with the current PSF, each bead tracked from plane to plane and fitted
//! with an elliptical Gaussian — a first pass with free orientation from the middle plane, and a second pass
//! from each channel's turning point with its in-focus PSF and the orientation fixed to the calibrated one.

use ndarray::Array2;
use rayon::prelude::*;

use crate::calibrate::psf::{average_psf, NEIGHBOUR_PASSES};
use crate::calibrate::stats::{circular_median_pi, median, nearest_index, wrap_theta};
use crate::calibrate::{failed, BeadFit, CalibrateError, CalibrateParams, Fits, Progress, Stage};
use crate::localize::deconvolve::Wiener;
use crate::localize::fit::gaussian::{
    EllipticalGaussian, EllipticalGaussianFreeTheta, FitOptions, Fitter,
};
use crate::localize::fit::FitStatus;

/// Pass 1 (steps 3–4): each channel's PSF from the middle plane at the bead positions `beads` (per bead, per
/// channel), every plane deconvolved with it, the beads tracked and fitted with free θ. `origins`: each
/// channel's bead reference point in the PSF windows of side `window` (row, col px).
///
/// # Errors
/// No usable PSF, deconvolution errors.
pub(super) fn first_pass(
    chans: &[Vec<Array2<f32>>],
    beads: &[[(f64, f64); 2]],
    window: usize,
    origins: [(f64, f64); 2],
    params: &CalibrateParams,
    progress: Progress<'_>,
) -> Result<[Fits; 2], CalibrateError> {
    let k_mid = chans[0].len() / 2;
    let start: Vec<Vec<(f64, f64)>> = (0..2)
        .map(|c| beads.iter().map(|b| b[c]).collect())
        .collect();
    let mut psf_mid: Vec<Array2<f32>> = Vec::new();
    for c in 0..2 {
        let psf = average_psf(
            &chans[c][k_mid],
            &start[c],
            window,
            origins[c],
            NEIGHBOUR_PASSES,
        )
        .ok_or_else(|| CalibrateError::Failed("could not build the initial PSF".into()))?;
        psf_mid.push(psf);
    }
    let mut fits: [Fits; 2] = [Vec::new(), Vec::new()];
    for c in 0..2 {
        let decon = deconvolve_all(&chans[c], &psf_mid[c], origins[c], params.nsr, 1, progress)?;
        fits[c] = track_and_fit_from(&decon, &start[c], k_mid, None, params.fit_window_px);
        progress(Stage::Fit(1), c + 1, 2);
    }
    Ok(fits)
}

/// The result of pass 2: what localisation deconvolves and fits with, and the fits.
pub(super) struct SecondPass {
    /// In-focus PSF of each channel (at its turning point, unit sum).
    pub(super) psf_focus: Vec<Array2<f32>>,
    /// Calibrated orientation of each channel's deconvolved spots (rad).
    pub(super) theta: [f64; 2],
    /// Plane of each channel's in-focus PSF.
    pub(super) deconv_plane: [usize; 2],
    /// The bead fits of each channel with θ fixed.
    pub(super) fits: [Fits; 2],
}

/// Pass 2 (step 6): each channel's PSF rebuilt at its turning point `tp` (nm) from the pass-1 positions there,
/// the orientation from the pass-1 fits within ±5 planes, every plane deconvolved again and the beads
/// tracked from the turning point with θ fixed.
///
/// # Errors
/// Fewer than 3 beads fitted at a turning point, no usable PSF, deconvolution errors.
#[allow(clippy::too_many_arguments)]
pub(super) fn second_pass(
    chans: &[Vec<Array2<f32>>],
    z: &[f64],
    tp: [f64; 2],
    first: &[Fits; 2],
    window: usize,
    origins: [(f64, f64); 2],
    params: &CalibrateParams,
    progress: Progress<'_>,
) -> Result<SecondPass, CalibrateError> {
    let np = z.len();
    let mut theta = [0.0; 2];
    let mut deconv_plane = [0usize; 2];
    let mut psf_focus: Vec<Array2<f32>> = Vec::new();
    let mut fits: [Fits; 2] = [Vec::new(), Vec::new()];
    for c in 0..2 {
        let k_tp = nearest_index(z, tp[c]);
        deconv_plane[c] = k_tp;
        let at_tp: Vec<(f64, f64)> = first[c]
            .iter()
            .filter_map(|f| f[k_tp].map(|b| (b.x, b.y)))
            .collect();
        // The PSF from the beads fitted at the turning point; the tracking also from the others' predicted
        // positions there (a bead lost near focus in pass 1 is otherwise lost for good).
        let pos = start_positions(&first[c], k_tp);
        let good = at_tp;
        if good.len() < 3 {
            return failed(format!(
                "channel {}: fewer than 3 beads fitted at its turning point (z = {:.0} nm)",
                c + 1,
                z[k_tp]
            ));
        }
        psf_focus.push(
            average_psf(&chans[c][k_tp], &good, window, origins[c], NEIGHBOUR_PASSES)
                .ok_or_else(|| CalibrateError::Failed("could not build the in-focus PSF".into()))?,
        );
        theta[c] = orientation_near(&first[c], k_tp, np);
        let decon = deconvolve_all(
            &chans[c],
            &psf_focus[c],
            origins[c],
            params.nsr,
            2,
            progress,
        )?;
        fits[c] = track_and_fit_from(&decon, &pos, k_tp, Some(theta[c]), params.fit_window_px);
        progress(Stage::Fit(2), c + 1, 2);
    }
    Ok(SecondPass {
        psf_focus,
        theta,
        deconv_plane,
        fits,
    })
}

/// Each bead's start for tracking from plane `k_tp`: its pass-1 fit there, else its fit at the nearest
/// plane where it was fitted moved by the median translation, between that plane and `k_tp`, of the beads
/// fitted at both (the beads share the PSF's translation with depth; the bead's own fit alone when no bead
/// was fitted at both); NaN for a bead never fitted.
pub(super) fn start_positions(fits: &Fits, k_tp: usize) -> Vec<(f64, f64)> {
    let np = fits.first().map_or(0, Vec::len);
    fits.iter()
        .map(|f| {
            if let Some(b) = f.get(k_tp).copied().flatten() {
                return (b.x, b.y);
            }
            let nearest = (1..np).find_map(|d| {
                [k_tp.checked_sub(d), Some(k_tp + d)]
                    .into_iter()
                    .flatten()
                    .filter(|&k| k < np)
                    .find_map(|k| f[k].map(|b| (k, b)))
            });
            let Some((k, b)) = nearest else {
                return (f64::NAN, f64::NAN);
            };
            let (dx, dy): (Vec<f64>, Vec<f64>) = fits
                .iter()
                .filter_map(|g| match (g[k], g[k_tp]) {
                    (Some(a), Some(t)) => Some((t.x - a.x, t.y - a.y)),
                    _ => None,
                })
                .unzip();
            if dx.is_empty() {
                return (b.x, b.y);
            }
            (b.x + median(&dx), b.y + median(&dy))
        })
        .collect()
}

/// Orientation (rad) of a channel's deconvolved spots: the circular median of the free-θ fits of the planes
/// within ±5 of `k_tp` whose widths differ by more than 5 % (0 if there are none).
fn orientation_near(fits: &Fits, k_tp: usize, np: usize) -> f64 {
    let mut th = Vec::new();
    for f in fits {
        for b in f
            .iter()
            .take((k_tp + 6).min(np))
            .skip(k_tp.saturating_sub(5))
            .flatten()
        {
            if (b.sx - b.sy).abs() > 0.05 * b.sx.max(b.sy) {
                th.push(wrap_theta(b.theta));
            }
        }
    }
    if th.is_empty() {
        0.0
    } else {
        circular_median_pi(&th)
    }
}

/// The beads tracked in both channels on at least half of the `np` planes: their fits per channel and their
/// indices in `fits`.
///
/// # Errors
/// Fewer than 3 such beads.
pub(super) fn tracked_in_both(
    fits: &[Fits; 2],
    np: usize,
) -> Result<([Fits; 2], Vec<usize>), CalibrateError> {
    let nb = fits[0].len();
    let keep: Vec<bool> = (0..nb).map(|i| planes_in_both(fits, i) * 2 >= np).collect();
    let used: Vec<usize> = (0..nb).filter(|&i| keep[i]).collect();
    if used.len() < 3 {
        return failed(format!(
            "only {} beads could be tracked through the stack",
            used.len()
        ));
    }
    let f1: Fits = used.iter().map(|&i| fits[0][i].clone()).collect();
    let f2: Fits = used.iter().map(|&i| fits[1][i].clone()).collect();
    Ok(([f1, f2], used))
}

/// Planes on which both channels fitted bead `i` of `fits`.
pub(super) fn planes_in_both(fits: &[Fits; 2], i: usize) -> usize {
    fits[0][i]
        .iter()
        .zip(&fits[1][i])
        .filter(|(a, b)| a.is_some() && b.is_some())
        .count()
}

/// Deconvolve every plane with a Wiener filter (one planned filter per worker thread).
fn deconvolve_all(
    planes: &[Array2<f32>],
    psf: &Array2<f32>,
    origin: (f64, f64),
    nsr: f64,
    pass: u8,
    progress: Progress<'_>,
) -> Result<Vec<Array2<f32>>, CalibrateError> {
    let (h, w) = planes[0].dim();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let n = planes.len();
    planes
        .par_iter()
        .map_init(
            || Wiener::new(h, w, psf.view(), origin, nsr),
            |wf, p| {
                let wf = wf
                    .as_mut()
                    .map_err(|e| CalibrateError::Failed(format!("Wiener filter: {e}")))?;
                let mut out = Array2::<f32>::zeros((h, w));
                wf.apply_into(p.view(), out.view_mut())
                    .map_err(|e| CalibrateError::Failed(format!("deconvolution: {e}")))?;
                let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(Stage::Deconvolve(pass), d, n);
                Ok(out)
            },
        )
        .collect()
}

/// Fit one bead on a deconvolved plane in a window centred at the predicted position.
fn fit_at(
    img: &Array2<f32>,
    pred: (f64, f64),
    win: usize,
    theta: Option<f64>,
    free: &mut Fitter<EllipticalGaussianFreeTheta, 7>,
    fixed: &mut Option<Fitter<EllipticalGaussian, 6>>,
    buf: &mut Vec<f32>,
) -> Option<BeadFit> {
    let (h, w) = img.dim();
    let half = (win / 2) as i64;
    let c0 = pred.0.floor() as i64 - half;
    let r0 = pred.1.floor() as i64 - half;
    if c0 < 0 || r0 < 0 || c0 + win as i64 > w as i64 || r0 + win as i64 > h as i64 {
        return None;
    }
    buf.clear();
    for r in 0..win {
        for c in 0..win {
            buf.push(img[(r0 as usize + r, c0 as usize + c)]);
        }
    }
    let (px, py) = (pred.0 - c0 as f64, pred.1 - r0 as f64);
    let (mn, mx) = buf
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let amp = (mx - mn) as f64;
    let res = match (theta, fixed.as_mut()) {
        (Some(t), Some(fx)) => {
            let init = [px, py, 1.5, 1.5, amp, mn as f64];
            let r = fx.fit(buf, win, win, Some(&init));
            if r.status != FitStatus::Converged {
                return None;
            }
            let p = r.params;
            (
                p[0],
                p[1],
                p[2],
                p[3],
                t,
                p[4],
                r.std_errors[0],
                r.std_errors[1],
            )
        }
        _ => {
            // σx ≠ σy: at σx = σy the orientation is not identifiable and the first step would be singular.
            let init = [px, py, 1.8, 1.3, amp, mn as f64, 0.3];
            let r = free.fit(buf, win, win, Some(&init));
            if r.status != FitStatus::Converged {
                return None;
            }
            let p = r.params;
            (
                p[0],
                p[1],
                p[2],
                p[3],
                p[6],
                p[4],
                r.std_errors[0],
                r.std_errors[1],
            )
        }
    };
    let (x, y) = (res.0 + c0 as f64, res.1 + r0 as f64);
    if !(x.is_finite() && y.is_finite() && res.5 > 0.0) || (x - pred.0).hypot(y - pred.1) > 2.5 {
        return None;
    }
    Some(BeadFit {
        x,
        y,
        sx: res.2.abs(),
        sy: res.3.abs(),
        theta: res.4,
        amp: res.5,
        ex: res.6,
        ey: res.7,
    })
}

/// Track each bead from plane `k0` outwards and fit it on every plane (free θ when `theta` is `None`).
fn track_and_fit_from(
    decon: &[Array2<f32>],
    start: &[(f64, f64)],
    k0: usize,
    theta: Option<f64>,
    win: usize,
) -> Vec<Vec<Option<BeadFit>>> {
    let np = decon.len();
    let opts = FitOptions::default();
    start
        .par_iter()
        .map_init(
            || {
                let free = Fitter::new(EllipticalGaussianFreeTheta::new(), opts);
                let fixed = theta.and_then(|t| {
                    EllipticalGaussian::new(t)
                        .ok()
                        .and_then(|m| Fitter::new(m, opts).ok())
                });
                (free, fixed, Vec::with_capacity(win * win))
            },
            |(free, fixed, buf), &p0| {
                let mut out: Vec<Option<BeadFit>> = vec![None; np];
                let Ok(free) = free.as_mut() else {
                    return out;
                };
                if !(p0.0.is_finite() && p0.1.is_finite()) {
                    return out;
                }
                for dir in [1i64, -1] {
                    let mut hist: Vec<(f64, f64)> = vec![p0];
                    let mut misses = 0;
                    let mut k = k0 as i64 + if dir == 1 { 0 } else { -1 };
                    while k >= 0 && (k as usize) < np {
                        let n = hist.len();
                        let pred = if n >= 2 {
                            let (a, b) = (hist[n - 1], hist[n - 2]);
                            (2.0 * a.0 - b.0, 2.0 * a.1 - b.1)
                        } else {
                            hist[n - 1]
                        };
                        match fit_at(&decon[k as usize], pred, win, theta, free, fixed, buf) {
                            Some(f) => {
                                out[k as usize] = Some(f);
                                hist.push((f.x, f.y));
                                misses = 0;
                            }
                            None => {
                                hist.push(pred);
                                misses += 1;
                                if misses > 5 {
                                    break;
                                }
                            }
                        }
                        k += dir;
                    }
                }
                out
            },
        )
        .collect()
}
