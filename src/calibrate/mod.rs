//! Calibration from a through-focus stack of a flat bead layer (thesis §4.2, §4.4, §2.7.2).
//!
//! Steps (each channel separately unless said otherwise):
//! 1. ADU → photoelectrons with the setup's camera; split the frame into the two channel regions.
//! 2. **Beads**: matched filter of the middle plane with the setup's model PSF (a Wiener filter with a large
//!    NSR), candidates above threshold, **pairing across channels** without prior knowledge
//!    ([`crate::localize::pair::estimate_affine`]); edge, neighbour (isolation) and aggregate (brightness) filters.
//! 3. **Empirical PSF**: bead windows registered sub-pixel (Fourier shift), trimmed mean over beads, unit
//!    sum; then [`NEIGHBOUR_PASSES`] corrections: every bead's image is modelled with the current PSF (its
//!    amplitude by least squares), the model frame is subtracted, the background is the residual frame's
//!    robust level, and each bead's window is rebuilt from the residual plus its own model — so the
//!    neighbours' light inside the window (beads are typically closer than the cubic PSF's extent) and
//!    the pedestal their tails put on a border-ring estimate no longer enter the PSF.
//! 4. **Deconvolve** every plane with the current PSF (Wiener), **track** each bead from plane to plane and fit
//!    an elliptical Gaussian by Levenberg–Marquardt (free θ in the first pass).
//! 5. Decompose the bead trajectories into a per-bead position and a common per-plane translation `s(z)`;
//!    fit `s` along its principal direction by a quadratic: its vertex is the channel's **turning point**
//!    (focus); the nominal focus is the mean of both (thesis Eq. 4.3).
//! 6. Rebuild each channel's PSF at its turning point (the in-focus PSF point localisation deconvolves with),
//!    deconvolve and fit again with θ fixed to the calibrated orientation; build the PSF stacks of every plane.
//! 7. **Channel map** at the nominal focus: bead positions averaged over the planes within
//!    `focus_average_nm` (after removing the common translation), a global affine and a piecewise-affine map
//!    over their Delaunay triangulation; per-plane re-localisation residual, leave-one-out residuals for both.
//! 8. **Disparity → z**: signed disparity `u·(p₂ − F(p₁))` along the calibrated direction `u`; per-plane means
//!    fitted by a polynomial chosen by cross-validation, inverted over the usable range; per-section tables.
//! 9. **Lateral tables**: each channel's translation versus z relative to its turning point (thesis `D_xy±`).
//! 10. **Precision model**: scale factors between the fitter's reported errors and the scatter of
//!     consecutive planes, so localisation reports calibrated uncertainties.

// Parallel per-bead / per-plane arrays are indexed together throughout; iterator chains would obscure that.
#![allow(clippy::needless_range_loop)]

use std::f64::consts::PI;

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;
use rustfft::num_complex::Complex64;
use rustfft::FftPlanner;
use serde::{Deserialize, Serialize};

use crate::instrument::camera::Camera;
use crate::instrument::psf::{Deriv, PsfModel};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::pupil_from_setup;
use crate::localize::deconvolve::Wiener;
use crate::localize::detect::{self, DetectParams};
use crate::localize::fit::gaussian::{
    EllipticalGaussian, EllipticalGaussianFreeTheta, FitOptions, Fitter,
};
use crate::localize::fit::FitStatus;
use crate::localize::pair::{estimate_affine, EstimateOptions};
use crate::profile::channel_map::{summarize_loo, PiecewiseAffine};
use crate::profile::ztable::{
    default_table_specs, fit_table, select_curve, Curve, CurveSpec, LateralTable, Poly,
    SectionTables,
};
use crate::profile::{
    CalibrationSummary, ChannelMaps, Fiducials, PrecisionModel, Profile, PsfInfo, PROFILE_SCHEMA,
};
use crate::util::fft::fft2_square;
use crate::util::geometry::Rect;

/// Errors of the calibration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CalibrateError {
    /// An option or the input is invalid.
    #[error("{0}")]
    Input(String),
    /// The data do not allow a calibration (e.g. no beads).
    #[error("calibration failed: {0}")]
    Failed(String),
}

fn input<T>(msg: impl Into<String>) -> Result<T, CalibrateError> {
    Err(CalibrateError::Input(msg.into()))
}

fn failed<T>(msg: impl Into<String>) -> Result<T, CalibrateError> {
    Err(CalibrateError::Failed(msg.into()))
}

/// Depth of each plane of the calibration stack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ZAxis {
    /// Plane k at `start_nm + k·step_nm`.
    Uniform {
        /// Depth of the first plane (nm).
        start_nm: f64,
        /// Step (nm).
        step_nm: f64,
    },
    /// One depth per plane (nm).
    List(Vec<f64>),
}

impl ZAxis {
    /// Depths of `n` planes.
    ///
    /// # Errors
    /// Zero or non-finite step, a list of the wrong length, non-monotone or non-finite depths.
    pub fn depths(&self, n: usize) -> Result<Vec<f64>, CalibrateError> {
        let z: Vec<f64> = match self {
            ZAxis::Uniform { start_nm, step_nm } => {
                if !start_nm.is_finite() {
                    return input(format!("--z-start-nm must be finite, got {start_nm}"));
                }
                if !step_nm.is_finite() || *step_nm == 0.0 {
                    return input(format!(
                        "--z-step-nm must be finite and non-zero, got {step_nm}"
                    ));
                }
                (0..n).map(|k| start_nm + k as f64 * step_nm).collect()
            }
            ZAxis::List(v) => {
                if v.len() != n {
                    return input(format!(
                        "--z-file has {} depths but the stack has {n} planes",
                        v.len()
                    ));
                }
                if v.iter().any(|z| !z.is_finite()) {
                    return input("--z-file: depths must be finite");
                }
                v.clone()
            }
        };
        let inc = z.windows(2).all(|w| w[1] > w[0]);
        let dec = z.windows(2).all(|w| w[1] < w[0]);
        if !(inc || dec) {
            return input("plane depths must be strictly monotone");
        }
        Ok(z)
    }
}

/// Per-channel PSF stacks (one plane per calibration depth).
type PsfStacks = Vec<Vec<Array2<f32>>>;

/// Options of the calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrateParams {
    /// Wiener noise-to-signal ratio of the deconvolution (relative to |H(0)|² = 1); localisation uses the same.
    pub nsr: f64,
    /// PSF window side (px, odd); `None`: from the model PSF's extent, at most half the channel.
    pub psf_window_px: Option<usize>,
    /// Window side (px, odd, ≥ the PSF window) of the stacks the spline PSF of the joint MLE is built from;
    /// `None`: 2.5 × the PSF window, at most 2.4 × the smallest bead spacing and the channel side (see
    /// `default_spline_window`). Larger windows capture more of the cubic PSF's halo (only the spline uses
    /// them; the Gaussian pipeline keeps the PSF window).
    #[serde(default)]
    pub spline_window_px: Option<usize>,
    /// Fit window side on deconvolved images (px, odd).
    pub fit_window_px: usize,
    /// Detection threshold of the matched filter (robust σ).
    pub threshold_sigma: f64,
    /// Beads closer than this to another bead are not used (px).
    pub isolation_px: f64,
    /// Beads brighter than this factor × the median are aggregates.
    pub aggregate_factor: f64,
    /// Field sections (x, y) of the per-section tables.
    pub sections: (usize, usize),
    /// Beads needed for a section's own table.
    pub min_beads_per_section: usize,
    /// Planes within this distance of the nominal focus are averaged for the focus map (nm).
    pub focus_average_nm: f64,
    /// Candidate curves of the disparity table (chosen by cross-validation).
    pub table_specs: Vec<CurveSpec>,
}

impl Default for CalibrateParams {
    fn default() -> Self {
        Self {
            nsr: 0.02,
            psf_window_px: None,
            spline_window_px: None,
            fit_window_px: 11,
            threshold_sigma: 6.0,
            isolation_px: 8.0,
            aggregate_factor: 1.8,
            sections: (3, 3),
            min_beads_per_section: 4,
            focus_average_nm: 1000.0,
            table_specs: default_table_specs(),
        }
    }
}

/// Stage of a running calibration, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Converting and splitting frames.
    Load,
    /// Deconvolving planes (pass 1 or 2).
    Deconvolve(u8),
    /// Fitting beads (pass 1 or 2).
    Fit(u8),
    /// PSF stacks.
    PsfStacks,
    /// Maps and tables.
    Tables,
}

/// Progress callback: (stage, done, total).
pub type Progress<'a> = &'a (dyn Fn(Stage, usize, usize) + Sync);

/// One bead fit on a deconvolved plane (px, channel region coordinates, centre of first pixel 0.5).
#[derive(Debug, Clone, Copy, PartialEq)]
struct BeadFit {
    x: f64,
    y: f64,
    sx: f64,
    sy: f64,
    theta: f64,
    amp: f64,
    ex: f64,
    ey: f64,
}

/// Minimal sizes.
const MIN_PLANES: usize = 5;

/// Padding (px) of the patch that is Fourier-shifted when registering bead windows.
const REGISTER_PAD: usize = 4;

/// Calibrate from a stack of frames (ADU, full frames, rows = y).
///
/// `source_file` / `source_sha256` are recorded in the profile's metadata.
///
/// # Errors
/// Invalid input (fewer than 5 planes, frames not matching the setup's regions, non-finite pixels, bad z axis),
/// or data that do not allow a calibration (no beads, no turning point, no monotone disparity).
pub fn calibrate(
    setup: &Setup,
    frames: &[Array2<f32>],
    z_axis: &ZAxis,
    params: &CalibrateParams,
    source: (Option<String>, Option<String>),
    progress: Progress<'_>,
) -> Result<Profile, CalibrateError> {
    if frames.len() < MIN_PLANES {
        return input(format!(
            "the calibration stack has {} planes; at least {MIN_PLANES} are needed",
            frames.len()
        ));
    }
    if !(params.nsr.is_finite() && params.nsr > 0.0) {
        return input(format!("--nsr must be > 0, got {}", params.nsr));
    }
    if params.fit_window_px < 5 || params.fit_window_px.is_multiple_of(2) {
        return input("--fit-window-px must be odd and ≥ 5");
    }
    let z = z_axis.depths(frames.len())?;
    let (fh, fw) = frames[0].dim();
    if frames.iter().any(|f| f.dim() != (fh, fw)) {
        return input("all planes must have the same size");
    }
    let rects = setup.channel_rects(fw, fh).map_err(|e| {
        CalibrateError::Input(format!(
            "stack size {fw}×{fh} px does not match the setup: {e}"
        ))
    })?;
    let camera = Camera::from_spec(&setup.camera, None, None)
        .map_err(|e| CalibrateError::Input(format!("camera: {e}")))?;
    let pix = setup.pixel_size_nm;
    let np = frames.len();

    // 1. Photoelectrons per channel.
    let chans: Vec<Vec<Array2<f32>>> = (0..2)
        .map(|c| {
            frames
                .par_iter()
                .map(|f| to_channel(&camera, f.view(), &rects[c]))
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<Vec<_>, _>>()?;
    progress(Stage::Load, np, np);

    // 2. Beads in the middle plane: model-PSF matched filter, candidates, cross-channel pairing.
    let k_mid = np / 2;
    let base = pupil_from_setup(setup);
    let (cw, ch) = (rects[0].width, rects[0].height);
    let z_lo = z.iter().copied().fold(f64::INFINITY, f64::min);
    let z_hi = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let offsets = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let window = match params.psf_window_px {
        Some(w) if w >= 9 && w % 2 == 1 => w,
        Some(w) => return input(format!("--psf-window-px must be odd and ≥ 9, got {w}")),
        None => {
            let m = PsfModel::new(&base, pix, -1.0, 1.0, 0)
                .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
            let w = model_extent_px(&m).min(cw.min(ch) / 2);
            w | 1
        }
    };
    // The spline window asked for (checked here, before any work); the default is chosen from the beads'
    // spacing once they are found.
    if let Some(w) = params.spline_window_px {
        if !(w % 2 == 1 && w >= window && w <= cw.min(ch)) {
            return input(format!(
                "--spline-window-px must be odd, ≥ the PSF window ({window} px) and ≤ the channel \
                 ({} px), got {w}",
                cw.min(ch)
            ));
        }
    }
    let mut templates = Vec::new();
    for c in 0..2 {
        let m = PsfModel::new(&base, pix, z_lo - offsets[c], z_hi - offsets[c], 0)
            .map_err(|e| CalibrateError::Input(format!("setup optics: {e}")))?;
        templates.push(model_template(&m, z[k_mid] - offsets[c], window));
    }
    let mut cands: Vec<Vec<detect::Candidate>> = Vec::new();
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
    let beads_detected = [cands[0].len(), cands[1].len()];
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
    let beads_paired = pairing.pairs.len();

    // Filters: edge, isolation (against every candidate of the channel), aggregates (brightness).
    let half_fit = (params.fit_window_px / 2 + 2) as f64;
    let sums: Vec<f64> = pairing
        .pairs
        .iter()
        .map(|&(a, _)| cands[0][a].sum as f64)
        .collect();
    let med_sum = median(&sums);
    let (mut rej_edge, mut rej_nb, mut rej_agg) = (0, 0, 0);
    let mut beads: Vec<[(f64, f64); 2]> = Vec::new();
    for (i, &(a, b)) in pairing.pairs.iter().enumerate() {
        let p = [pts[0][a], pts[1][b]];
        let near_edge = p.iter().any(|&(x, y)| {
            x < half_fit || y < half_fit || x > cw as f64 - half_fit || y > ch as f64 - half_fit
        });
        if near_edge {
            rej_edge += 1;
            continue;
        }
        // Neighbours: other paired beads (unpaired candidates are mostly side lobes of the cubic PSF).
        let crowded = pairing.pairs.iter().any(|&(a2, b2)| {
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
    if beads.len() < 3 {
        return failed(format!(
            "only {} usable beads after filtering ({} paired; {rej_edge} at the edge, {rej_nb} crowded, \
             {rej_agg} aggregates)",
            beads.len(),
            beads_paired
        ));
    }
    let spline_window = params
        .spline_window_px
        .unwrap_or_else(|| default_spline_window(window, min_bead_spacing_px(&beads), cw.min(ch)));

    // 3.–4. Pass 1: PSF from the middle plane at the candidate positions, deconvolve, track and fit (free θ).
    let start: Vec<Vec<(f64, f64)>> = (0..2)
        .map(|c| beads.iter().map(|b| b[c]).collect())
        .collect();
    let origin = (window as f64 / 2.0, window as f64 / 2.0);
    let mut psf_focus: Vec<Array2<f32>> = Vec::new();
    for c in 0..2 {
        let psf = average_psf(&chans[c][k_mid], &start[c], window, origin)
            .ok_or_else(|| CalibrateError::Failed("could not build the initial PSF".into()))?;
        psf_focus.push(psf);
    }
    let mut fits: Vec<Vec<Vec<Option<BeadFit>>>> = Vec::new();
    for c in 0..2 {
        let decon = deconvolve_all(&chans[c], &psf_focus[c], origin, params.nsr, 1, progress)?;
        fits.push(track_and_fit_from(
            &decon,
            &start[c],
            k_mid,
            None,
            params.fit_window_px,
        ));
        progress(Stage::Fit(1), c + 1, 2);
    }

    // 5. Turning points from pass 1.
    let mut tp = [0.0; 2];
    for c in 0..2 {
        let (_, shift) = decompose(&fits[c], np);
        tp[c] = turning_point(&z, &shift)?.0;
    }

    // 6. Pass 2: PSF at each channel's turning point, θ fixed.
    let mut theta = [0.0; 2];
    let mut deconv_plane = [0usize; 2];
    let mut final_fits: Vec<Vec<Vec<Option<BeadFit>>>> = Vec::new();
    for c in 0..2 {
        let k_tp = nearest_index(&z, tp[c]);
        deconv_plane[c] = k_tp;
        let pos: Vec<(f64, f64)> = fits[c]
            .iter()
            .map(|f| f[k_tp].map_or((f64::NAN, f64::NAN), |b| (b.x, b.y)))
            .collect();
        let good: Vec<(f64, f64)> = pos.iter().copied().filter(|p| p.0.is_finite()).collect();
        if good.len() < 3 {
            return failed(format!(
                "channel {}: fewer than 3 beads fitted at its turning point (z = {:.0} nm)",
                c + 1,
                z[k_tp]
            ));
        }
        psf_focus[c] = average_psf(&chans[c][k_tp], &good, window, origin)
            .ok_or_else(|| CalibrateError::Failed("could not build the in-focus PSF".into()))?;
        // Orientation from the free-θ fits near the turning point (±5 planes).
        let mut th = Vec::new();
        for f in &fits[c] {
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
        theta[c] = if th.is_empty() {
            0.0
        } else {
            circular_median_pi(&th)
        };
        let decon = deconvolve_all(&chans[c], &psf_focus[c], origin, params.nsr, 2, progress)?;
        let st: Vec<(f64, f64)> = pos;
        final_fits.push(track_and_fit_from(
            &decon,
            &st,
            k_tp,
            Some(theta[c]),
            params.fit_window_px,
        ));
        progress(Stage::Fit(2), c + 1, 2);
    }
    let fits = final_fits;
    let nb = beads.len();

    // Beads must be tracked in both channels; keep those with ≥ 50 % of planes in both.
    let mut keep = vec![true; nb];
    for (i, k) in keep.iter_mut().enumerate() {
        let both = (0..np)
            .filter(|&p| fits[0][i][p].is_some() && fits[1][i][p].is_some())
            .count();
        *k = both * 2 >= np;
    }
    let used: Vec<usize> = (0..nb).filter(|&i| keep[i]).collect();
    if used.len() < 3 {
        return failed(format!(
            "only {} beads could be tracked through the stack",
            used.len()
        ));
    }
    let f1: Vec<Vec<Option<BeadFit>>> = used.iter().map(|&i| fits[0][i].clone()).collect();
    let f2: Vec<Vec<Option<BeadFit>>> = used.iter().map(|&i| fits[1][i].clone()).collect();
    let fc = [f1, f2];
    let nbu = used.len();

    // Final decomposition and turning points.
    let mut shifts: Vec<Vec<Option<(f64, f64)>>> = Vec::new();
    for c in 0..2 {
        let (_, s) = decompose(&fc[c], np);
        let (t, _) = turning_point(&z, &s)?;
        tp[c] = t;
        shifts.push(s);
    }
    let z_nom = 0.5 * (tp[0] + tp[1]);
    let k_f = nearest_index(&z, z_nom);

    // PSF stacks: channel c's beads averaged at every plane in `w × w` windows with origin `o`.
    let stack_of = |c: usize, w: usize, o: (f64, f64)| -> Vec<Array2<f32>> {
        (0..np)
            .into_par_iter()
            .map(|k| {
                let pos: Vec<(f64, f64)> = fc[c]
                    .iter()
                    .filter_map(|f| f[k].map(|b| (b.x, b.y)))
                    .collect();
                average_psf(&chans[c][k], &pos, w, o)
                    .unwrap_or_else(|| Array2::<f32>::from_elem((w, w), f32::NAN))
            })
            .collect()
    };
    let mut psf_stacks: PsfStacks = Vec::new();
    for c in 0..2 {
        psf_stacks.push(stack_of(c, window, origin));
        progress(Stage::PsfStacks, c + 1, 2);
    }

    // Spline PSF model of both channels (joint MLE), with the photon split measured on the beads: raw
    // window sums of the same bead in both channels at the planes within ±1 µm of the nominal focus.
    let spline = {
        let mut sums = Vec::new();
        for k in 0..np {
            if (z[k] - z[k_f]).abs() > 1000.0 + 1e-9 {
                continue;
            }
            let bg = [
                detect::estimate_background_noise(chans[0][k].view()).0,
                detect::estimate_background_noise(chans[1][k].view()).0,
            ];
            for i in 0..nbu {
                if let (Some(a), Some(b)) = (fc[0][i][k], fc[1][i][k]) {
                    sums.push((
                        crate::profile::spline::window_sum(&chans[0][k], a.x, a.y, 15, bg[0]),
                        crate::profile::spline::window_sum(&chans[1][k], b.x, b.y, 15, bg[1]),
                    ));
                }
            }
        }
        let frac = crate::profile::spline::channel_fraction_from_sums(&sums).unwrap_or(0.5);
        // Stacks of a larger window for the spline only, if asked for.
        let wide: Option<(PsfStacks, (f64, f64))> = (spline_window > window).then(|| {
            let o = (spline_window as f64 / 2.0, spline_window as f64 / 2.0);
            ((0..2).map(|c| stack_of(c, spline_window, o)).collect(), o)
        });
        let (stacks, so) = match &wide {
            Some((st, o)) => (st, *o),
            None => (&psf_stacks, origin),
        };
        crate::profile::spline::SplineModel::build(
            stacks,
            &z,
            [so, so],
            frac,
            crate::profile::spline::DEFAULT_Z_SMOOTH_NM,
        )
        .ok()
        .map(std::sync::Arc::new)
    };

    // 7. Channel map at the nominal focus from positions averaged over nearby planes.
    let avg_planes: Vec<usize> = (0..np)
        .filter(|&k| (z[k] - z[k_f]).abs() <= params.focus_average_nm + 1e-9)
        .collect();
    let pos_at_focus = |c: usize, i: usize| -> Option<(f64, f64)> {
        let sf = shifts[c][k_f]?;
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
        for &k in &avg_planes {
            if let (Some(b), Some(s)) = (fc[c][i][k], shifts[c][k]) {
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
    for i in 0..nbu {
        if let (Some(a), Some(b)) = (pos_at_focus(0, i), pos_at_focus(1, i)) {
            p1f.push(a);
            p2f.push(b);
            fid_idx.push(i);
        }
    }
    if p1f.len() < 3 {
        return failed("fewer than 3 beads at the nominal focus for the channel map");
    }
    let map = PiecewiseAffine::fit(&p1f, &p2f)
        .map_err(|e| CalibrateError::Failed(format!("channel map: {e}")))?;
    let loo = PiecewiseAffine::leave_one_out_residuals(&p1f, &p2f)
        .map_err(|e| CalibrateError::Failed(format!("channel map LOO: {e}")))?;
    let aloo = PiecewiseAffine::affine_leave_one_out_residuals(&p1f, &p2f)
        .map_err(|e| CalibrateError::Failed(format!("affine LOO: {e}")))?;
    let loo_s = summarize_loo(&loo);
    // Compare the affine on the same (interior) beads as the piecewise map.
    let aloo_same: Vec<Option<f64>> = aloo
        .iter()
        .zip(&loo)
        .map(|(a, p)| if p.is_some() { *a } else { None })
        .collect();
    let aloo_s = summarize_loo(&aloo_same);
    // Per-plane re-localisation residual of the map.
    let mut rs = Vec::new();
    for &i in &fid_idx {
        for &k in &avg_planes {
            if let (Some(a), Some(b), Some(s1), Some(s2), Some(f1s), Some(f2s)) = (
                fc[0][i][k],
                fc[1][i][k],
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
    let map_residual_nm = (rs.iter().sum::<f64>() / rs.len().max(1) as f64).sqrt() * pix;

    // 8. Disparity.
    let disp_vec = |i: usize, k: usize| -> Option<(f64, f64)> {
        let a = fc[0][i][k]?;
        let b = fc[1][i][k]?;
        let m = map.apply(a.x, a.y);
        Some((b.x - m.x, b.y - m.y))
    };
    // Direction: regression slope of the per-plane mean disparity vector on z.
    let mut mean_d: Vec<Option<(f64, f64)>> = vec![None; np];
    for (k, md) in mean_d.iter_mut().enumerate() {
        let v: Vec<(f64, f64)> = (0..nbu).filter_map(|i| disp_vec(i, k)).collect();
        if v.len() * 2 >= nbu {
            let n = v.len() as f64;
            *md = Some((
                v.iter().map(|p| p.0).sum::<f64>() / n,
                v.iter().map(|p| p.1).sum::<f64>() / n,
            ));
        }
    }
    let valid_k: Vec<usize> = (0..np).filter(|&k| mean_d[k].is_some()).collect();
    if valid_k.len() < MIN_PLANES {
        return failed("too few planes with beads in both channels");
    }
    let zbar = valid_k.iter().map(|&k| z[k]).sum::<f64>() / valid_k.len() as f64;
    let (mut gx, mut gy) = (0.0, 0.0);
    for &k in &valid_k {
        let (dx, dy) = mean_d[k].unwrap_or((0.0, 0.0));
        gx += (z[k] - zbar) * dx;
        gy += (z[k] - zbar) * dy;
    }
    let gn = gx.hypot(gy);
    if gn.is_nan() || gn <= 0.0 {
        return failed("the disparity does not change with z (no cubic mask or no focus offset?)");
    }
    let u = (gx / gn, gy / gn);
    let sd = |i: usize, k: usize| disp_vec(i, k).map(|(dx, dy)| (u.0 * dx + u.1 * dy) * pix);
    let per_plane_mean = |beads: &[usize]| -> (Vec<f64>, Vec<f64>) {
        let mut zz = Vec::new();
        let mut dd = Vec::new();
        for k in 0..np {
            let v: Vec<f64> = beads.iter().filter_map(|&i| sd(i, k)).collect();
            if !v.is_empty() && v.len() * 2 >= beads.len() {
                zz.push(z[k]);
                dd.push(v.iter().sum::<f64>() / v.len() as f64);
            }
        }
        (zz, dd)
    };
    let all: Vec<usize> = (0..nbu).collect();
    let (zz, dd) = per_plane_mean(&all);
    // The table needs d increasing with z; z may be given decreasing.
    let table = fit_table(&zz, &dd, &params.table_specs, z_nom, z_lo, z_hi, 0.2)
        .ok_or_else(|| CalibrateError::Failed("no monotone disparity → z relation found".into()))?;
    // Responsivity: slope of a straight line through the per-plane mean disparity within ±2 µm of the nominal
    // focus (the table's local derivative carries the deconvolution ripple of a few nm).
    let near: Vec<(f64, f64)> = zz
        .iter()
        .zip(&dd)
        .filter(|(z0, _)| (**z0 - z_nom).abs() <= 2000.0)
        .map(|(a, b)| (*a, *b))
        .collect();
    let resp = if near.len() >= 5 {
        slope(&near)
    } else {
        table.curve.deriv(z_nom)
    };
    // Sections over the reference channel's field.
    let (sx_n, sy_n) = params.sections;
    let field = (cw as f64 * pix, ch as f64 * pix);
    let mut sec = SectionTables {
        grid: (sx_n.max(1), sy_n.max(1)),
        field_nm: field,
        tables: Vec::new(),
        beads: Vec::new(),
    };
    let bead_ref: Vec<(f64, f64)> = (0..nbu)
        .map(|i| {
            let b = fc[0][i][k_f].or_else(|| fc[0][i].iter().flatten().next().copied());
            b.map_or((f64::NAN, f64::NAN), |b| (b.x * pix, b.y * pix))
        })
        .collect();
    for s_idx in 0..sec.grid.0 * sec.grid.1 {
        let members: Vec<usize> = (0..nbu)
            .filter(|&i| {
                bead_ref[i].0.is_finite() && sec.section_of(bead_ref[i].0, bead_ref[i].1) == s_idx
            })
            .collect();
        sec.beads.push(members.len());
        let t = if members.len() >= params.min_beads_per_section {
            let (zs, ds) = per_plane_mean(&members);
            fit_table(
                &zs,
                &ds,
                &[table.curve.spec()],
                z_nom,
                table.z_range_nm.0,
                table.z_range_nm.1,
                0.2,
            )
        } else {
            None
        };
        sec.tables.push(t);
    }
    // LUT residual on the calibration beads over the usable range.
    let (ulo, uhi) = table.z_range_nm;
    let mut errs = Vec::new();
    let mut pairs_zt = Vec::new();
    for i in 0..nbu {
        for k in 0..np {
            if z[k] < ulo || z[k] > uhi {
                continue;
            }
            if let Some(d) = sd(i, k) {
                let r = sec.z_of(&table, bead_ref[i].0, bead_ref[i].1, d);
                if r.z_nm.is_finite() {
                    errs.push((r.z_nm - z[k]).powi(2));
                    pairs_zt.push((z[k], r.z_nm));
                }
            }
        }
    }
    let lut_residual_nm = (errs.iter().sum::<f64>() / errs.len().max(1) as f64).sqrt();
    let lut_slope = slope(&pairs_zt);

    // 9. Lateral tables relative to each channel's turning point.
    let mut lateral = Vec::new();
    for c in 0..2 {
        let (zs, sxs, sys): (Vec<f64>, Vec<f64>, Vec<f64>) = {
            let mut a = (Vec::new(), Vec::new(), Vec::new());
            for k in 0..np {
                if let Some(s) = shifts[c][k] {
                    a.0.push(z[k]);
                    a.1.push(s.0);
                    a.2.push(s.1);
                }
            }
            a
        };
        let specs = default_table_specs();
        let sx_spec = select_curve(&zs, &sxs, &specs, 5).map_or(CurveSpec::Poly(2), |d| d.0);
        let sy_spec = select_curve(&zs, &sys, &specs, 5).map_or(CurveSpec::Poly(2), |d| d.0);
        let mut px = Curve::fit(&zs, &sxs, sx_spec)
            .ok_or_else(|| CalibrateError::Failed("lateral table fit".into()))?;
        let mut py = Curve::fit(&zs, &sys, sy_spec)
            .ok_or_else(|| CalibrateError::Failed("lateral table fit".into()))?;
        let (x0, y0) = (px.eval(tp[c]), py.eval(tp[c]));
        px.offset(-x0);
        py.offset(-y0);
        lateral.push(LateralTable {
            x: px,
            y: py,
            turning_point_nm: tp[c],
        });
    }

    // 10. Precision model from consecutive planes (differences remove the bead position and most systematics).
    let mut lat_scale = [1.0; 2];
    let mut lat_sigma: [Vec<f64>; 2] = [vec![f64::NAN; np], vec![f64::NAN; np]];
    for c in 0..2 {
        let mut num = Vec::new();
        let mut den = Vec::new();
        let mut per_k: Vec<Vec<f64>> = vec![Vec::new(); np];
        for i in 0..nbu {
            for k in 0..np - 1 {
                if let (Some(a), Some(b), Some(sa), Some(sb)) =
                    (fc[c][i][k], fc[c][i][k + 1], shifts[c][k], shifts[c][k + 1])
                {
                    let dx = (b.x - sb.0) - (a.x - sa.0);
                    let dy = (b.y - sb.1) - (a.y - sa.1);
                    num.push(0.5 * (dx * dx + dy * dy) / 2.0);
                    den.push(0.5 * (a.ex * a.ex + a.ey * a.ey + b.ex * b.ex + b.ey * b.ey) / 2.0);
                    per_k[k].push(0.5 * (dx * dx + dy * dy) / 2.0);
                }
            }
        }
        let n = num.iter().sum::<f64>();
        let d = den.iter().sum::<f64>();
        if d > 0.0 && n > 0.0 {
            lat_scale[c] = (n / d).sqrt();
        }
        for k in 0..np {
            if per_k[k].len() >= 3 {
                lat_sigma[c][k] = (per_k[k].iter().sum::<f64>() / per_k[k].len() as f64).sqrt();
            }
        }
    }
    let disparity_scale = {
        let mut num = 0.0;
        let mut den = 0.0;
        for i in 0..nbu {
            for k in 0..np - 1 {
                if let (Some(a), Some(b)) = (sd(i, k), sd(i, k + 1)) {
                    let expected = table.curve.eval(z[k + 1]) - table.curve.eval(z[k]);
                    let diff = (b - a - expected) / pix;
                    num += diff * diff / 2.0;
                    let e = |k: usize| -> f64 {
                        let f1 = fc[0][i][k]
                            .map_or(0.0, |f| (u.0 * f.ex).powi(2) + (u.1 * f.ey).powi(2));
                        let f2 = fc[1][i][k]
                            .map_or(0.0, |f| (u.0 * f.ex).powi(2) + (u.1 * f.ey).powi(2));
                        f1 + f2
                    };
                    den += 0.5 * (e(k) + e(k + 1));
                }
            }
        }
        if den > 0.0 && num > 0.0 {
            (num / den).sqrt()
        } else {
            1.0
        }
    };

    // Widths per plane.
    let mut widths: [Vec<(f64, f64)>; 2] = [Vec::new(), Vec::new()];
    for c in 0..2 {
        for k in 0..np {
            let sx: Vec<f64> = fc[c].iter().filter_map(|f| f[k].map(|b| b.sx)).collect();
            let sy: Vec<f64> = fc[c].iter().filter_map(|f| f[k].map(|b| b.sy)).collect();
            widths[c].push(if sx.is_empty() {
                (f64::NAN, f64::NAN)
            } else {
                (median(&sx), median(&sy))
            });
        }
    }

    // Per-plane maps (for the dense depth-map mode).
    let plane_maps: Vec<Option<crate::profile::channel_map::PiecewiseParts>> = (0..np)
        .into_par_iter()
        .map(|k| {
            let mut a = Vec::new();
            let mut b = Vec::new();
            for i in 0..nbu {
                if let (Some(p), Some(q)) = (fc[0][i][k], fc[1][i][k]) {
                    a.push((p.x, p.y));
                    b.push((q.x, q.y));
                }
            }
            PiecewiseAffine::fit(&a, &b).ok().map(|m| m.to_parts())
        })
        .collect();
    progress(Stage::Tables, 1, 1);

    let mut fiducial_rows = Vec::new();
    for i in 0..nbu {
        for k in 0..np {
            if let (Some(a), Some(b)) = (fc[0][i][k], fc[1][i][k]) {
                fiducial_rows.push((i, k, a.x, a.y, b.x, b.y));
            }
        }
    }
    let id_src = format!(
        "{}|{}|{:?}",
        source.1.clone().unwrap_or_default(),
        serde_json::to_string(params).unwrap_or_default(),
        z_axis
    );
    let id = crate::util::sha256_hex(id_src.as_bytes())[..16].to_string();
    let sections_with_table = sec.tables.iter().filter(|t| t.is_some()).count();
    let summary = CalibrationSummary {
        schema: PROFILE_SCHEMA.to_string(),
        id,
        beads_used: nbu,
        beads_detected,
        beads_paired,
        beads_rejected_edge: rej_edge,
        beads_rejected_neighbour: rej_nb,
        beads_rejected_aggregate: rej_agg,
        channel_focus_nm: tp,
        nominal_focus_nm: z_nom,
        focus_separation_nm: tp[1] - tp[0],
        responsivity_nm_per_nm: resp.abs(),
        responsivity_px_per_um: resp.abs() * 1000.0 / pix,
        usable_z_range_nm: [table.z_range_nm.0, table.z_range_nm.1],
        map_residual_nm,
        map_loo_residual_nm: loo_s.rms * pix,
        affine_loo_residual_nm: aloo_s.rms * pix,
        lut_residual_nm,
        lut_slope,
        z_table_curve: table.curve.describe(),
        sections_with_table,
        planes: np,
        model_lateral_offset_nm: None,
        intensity_scale: None,
    };
    let created = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mut profile = Profile {
        schema: PROFILE_SCHEMA.to_string(),
        summary,
        ckm_version: env!("CARGO_PKG_VERSION").to_string(),
        created_unix_s: created,
        source_file: source.0,
        source_sha256: source.1,
        params: serde_json::to_value(params).unwrap_or(serde_json::Value::Null),
        setup: setup.clone(),
        frame_size_px: (fw, fh),
        rects,
        z_nm: z,
        psf: PsfInfo {
            window_px: window,
            origin_px: [origin, origin],
            deconvolution_plane: deconv_plane,
            nsr: params.nsr,
            fit_window_px: params.fit_window_px,
        },
        maps: ChannelMaps {
            focus_plane: k_f,
            affine: *map.global(),
            piecewise: map.to_parts(),
            disparity_dir: u,
        },
        z_table: table,
        sections: sec,
        lateral: [lateral[0].clone(), lateral[1].clone()],
        fit_theta_rad: theta,
        widths_px: widths,
        precision: PrecisionModel {
            lateral_scale: lat_scale,
            disparity_scale,
            lateral_sigma_px: lat_sigma,
        },
        fiducials: Fiducials {
            focus_positions_px: p1f
                .iter()
                .zip(&p2f)
                .map(|(a, b)| [a.0, a.1, b.0, b.1])
                .collect(),
        },
        psf_focus,
        psf_stacks,
        plane_maps,
        fiducial_rows,
        spline,
    };
    // Absolute centring predicted from the PSF model (a failure leaves it unknown rather than failing).
    profile.summary.model_lateral_offset_nm =
        crate::localize::model_lateral_offset_nm(&profile).ok();
    // Photometry of the Gaussian method from the calibrated PSFs (a failure leaves it to be computed on load).
    profile.summary.intensity_scale = crate::localize::intensity_scale(&profile).ok();
    Ok(profile)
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

/// Default spline window per PSF window: 2.5 × holds the cubic PSF's halo over the whole depth range
/// (a 95 px spline of a 63 px PSF window leaves light outside the model that a bright emitter's faint
/// "neighbours" are then fitted to: BENCHMARKS.md, session 10).
const SPLINE_WINDOW_PER_PSF_WINDOW: f64 = 2.5;
/// Largest default spline window per nearest-bead spacing: beyond ≈ 2.4 × the spacing the neighbours inside
/// each bead's window corrupt the averaged stacks (127 and 159 px on beads 40 px apart: BENCHMARKS.md).
const SPLINE_WINDOW_PER_BEAD_SPACING: f64 = 2.4;

/// Default side (px, odd) of the spline PSF's stacks: `SPLINE_WINDOW_PER_PSF_WINDOW` × the PSF window
/// `window`, at most `SPLINE_WINDOW_PER_BEAD_SPACING` × the smallest spacing of the calibration beads
/// `spacing_px` and the channel side `channel_px`, never below the PSF window.
fn default_spline_window(window: usize, spacing_px: f64, channel_px: usize) -> usize {
    let odd_floor = |v: f64| {
        let w = v.floor().max(1.0) as usize;
        if w % 2 == 1 {
            w
        } else {
            w - 1
        }
    };
    let want = (SPLINE_WINDOW_PER_PSF_WINDOW * window as f64).ceil() as usize | 1;
    let by_spacing = if spacing_px.is_finite() {
        odd_floor(SPLINE_WINDOW_PER_BEAD_SPACING * spacing_px)
    } else {
        want
    };
    want.min(by_spacing)
        .min(odd_floor(channel_px as f64))
        .max(window)
}

/// Smallest distance (px) between two beads in either channel (∞ for fewer than two beads).
fn min_bead_spacing_px(beads: &[[(f64, f64); 2]]) -> f64 {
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

/// Neighbour-correction passes of `average_psf` (0 = plain trimmed mean with a border-ring background).
pub const NEIGHBOUR_PASSES: usize = 2;

/// Per-pixel trimmed mean (central 50 %, all values for fewer than 4 windows) of `wins`.
fn trimmed_mean(wins: &[Array2<f32>], window: usize) -> Array2<f32> {
    let n = wins.len();
    let mut out = Array2::<f32>::zeros((window, window));
    let mut vals = vec![0.0f32; n];
    let (lo, hi) = if n >= 4 { (n / 4, n - n / 4) } else { (0, n) };
    for r in 0..window {
        for c in 0..window {
            for (v, w) in vals.iter_mut().zip(wins) {
                *v = w[(r, c)];
            }
            vals.sort_by(|a, b| a.total_cmp(b));
            let sl = &vals[lo..hi];
            out[(r, c)] = sl.iter().sum::<f32>() / sl.len() as f32;
        }
    }
    out
}

/// Empirical PSF of one plane: sub-pixel registered bead windows (the bead's reference point lands at
/// `origin`, row/col px), trimmed mean, unit sum, refined by [`NEIGHBOUR_PASSES`] neighbour corrections
/// (module docs, step 3). `None` without a usable bead.
fn average_psf(
    img: &Array2<f32>,
    pos: &[(f64, f64)],
    window: usize,
    origin: (f64, f64),
) -> Option<Array2<f32>> {
    let (frame_bg, _) = detect::estimate_background_noise(img.view());
    let n = crate::instrument::psf::fast_size(window + 2 * REGISTER_PAD);
    let mut planner = FftPlanner::new();
    let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
    let plans = (&*fwd, &*inv);
    let pos: Vec<(f64, f64)> = pos
        .iter()
        .copied()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let wins: Vec<Array2<f32>> = pos
        .iter()
        .map(|&(x, y)| extract_registered(img, x, y, window, origin, 0.0, plans))
        .collect();
    if wins.is_empty() {
        return None;
    }
    let mut out = trimmed_mean(&wins, window);
    // First background: the border ring of the average (holds the PSF's own tails and neighbours'), or the
    // frame's robust level when lower.
    let mut ring: Vec<f32> = Vec::with_capacity(4 * window);
    for i in 0..window {
        ring.extend([
            out[(0, i)],
            out[(window - 1, i)],
            out[(i, 0)],
            out[(i, window - 1)],
        ]);
    }
    ring.sort_by(|a, b| a.total_cmp(b));
    let mut bg = ring[ring.len() / 2].min(frame_bg);
    out.mapv_inplace(|v| v - bg);
    if !normalise(&mut out) {
        return None;
    }
    let (h, w) = img.dim();
    for _ in 0..NEIGHBOUR_PASSES {
        // Amplitudes by least squares against the current PSF.
        let pp: f64 = out.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
        let amp: Vec<f64> = wins
            .iter()
            .map(|win| {
                let s: f64 = win
                    .iter()
                    .zip(out.iter())
                    .map(|(&d, &m)| (f64::from(d) - f64::from(bg)) * f64::from(m))
                    .sum();
                s / pp
            })
            .collect();
        // Model frame: every bead's PSF placed at its position (sub-pixel by the same Fourier shift).
        let mut model = Array2::<f32>::zeros((h, w));
        for (&(x, y), &a) in pos.iter().zip(&amp) {
            if !(a.is_finite() && a > 0.0) {
                continue;
            }
            let c0 = (x - origin.1).floor();
            let r0 = (y - origin.0).floor();
            let (gx, gy) = (x - origin.1 - c0, y - origin.0 - r0);
            let patch = extract_registered(
                &out,
                origin.1 - gx,
                origin.0 - gy,
                window,
                origin,
                0.0,
                plans,
            );
            for r in 0..window {
                let fr = r0 as i64 + r as i64;
                if fr < 0 || fr >= h as i64 {
                    continue;
                }
                for c in 0..window {
                    let fc = c0 as i64 + c as i64;
                    if fc >= 0 && fc < w as i64 {
                        model[(fr as usize, fc as usize)] += (a * f64::from(patch[(r, c)])) as f32;
                    }
                }
            }
        }
        let resid = img - &model;
        bg = detect::estimate_background_noise(resid.view()).0;
        // Each bead's window without its neighbours: residual + its own model, normalised by its amplitude.
        let cleaned: Vec<Array2<f32>> = pos
            .iter()
            .zip(&amp)
            .filter(|(_, &a)| a.is_finite() && a > 0.0)
            .map(|(&(x, y), &a)| {
                let mut r = extract_registered(&resid, x, y, window, origin, bg, plans);
                r.mapv_inplace(|v| (f64::from(v) / a) as f32);
                r + &out
            })
            .collect();
        if cleaned.is_empty() {
            break;
        }
        let mut next = trimmed_mean(&cleaned, window);
        if !normalise(&mut next) {
            break;
        }
        out = next;
    }
    Some(out)
}

/// Scale `a` to unit sum; false if its sum is not finite and positive.
fn normalise(a: &mut Array2<f32>) -> bool {
    let sum: f32 = a.iter().sum();
    if !(sum.is_finite() && sum > 0.0) {
        return false;
    }
    a.mapv_inplace(|v| v / sum);
    true
}

/// A `window × window` patch of `img − bg` in which image point `(x, y)` (px, centre convention) sits at window
/// point `origin` (row, col); the fractional shift is applied exactly with a Fourier phase ramp on a padded
/// patch. Pixels outside the image are 0.
fn extract_registered(
    img: &Array2<f32>,
    x: f64,
    y: f64,
    window: usize,
    origin: (f64, f64),
    bg: f32,
    plans: (&dyn rustfft::Fft<f64>, &dyn rustfft::Fft<f64>),
) -> Array2<f32> {
    let pad = REGISTER_PAD;
    let n = crate::instrument::psf::fast_size(window + 2 * pad);
    // Window pixel (r, c) samples the image at (x − ox + c + 0.5, y − oy + r + 0.5).
    let x0 = x - origin.1;
    let y0 = y - origin.0;
    let (ix, iy) = (x0.floor(), y0.floor());
    let (fx, fy) = (x0 - ix, y0 - iy);
    let (h, w) = img.dim();
    let mut buf = vec![Complex64::default(); n * n];
    for r in 0..n {
        for c in 0..n {
            let sr = iy as i64 + r as i64 - pad as i64;
            let sc = ix as i64 + c as i64 - pad as i64;
            if sr >= 0 && sc >= 0 && (sr as usize) < h && (sc as usize) < w {
                buf[r * n + c] = Complex64::new((img[(sr as usize, sc as usize)] - bg) as f64, 0.0);
            }
        }
    }
    let (fwd, inv) = plans;
    fft2_square(&mut buf, n, fwd);
    // Sample at +f: multiply by exp(+2πi f·δ), separable into a column and a row factor (n + n complex
    // exponentials instead of n², which dominated the calibration's time at 159 px windows).
    let freq = |k: usize| {
        if k <= n / 2 {
            k as f64
        } else {
            k as f64 - n as f64
        }
    };
    let ramp_x: Vec<Complex64> = (0..n)
        .map(|c| Complex64::from_polar(1.0 / (n * n) as f64, 2.0 * PI * freq(c) * fx / n as f64))
        .collect();
    let ramp_y: Vec<Complex64> = (0..n)
        .map(|r| Complex64::from_polar(1.0, 2.0 * PI * freq(r) * fy / n as f64))
        .collect();
    for (row, ey) in buf.chunks_exact_mut(n).zip(&ramp_y) {
        for (v, ex) in row.iter_mut().zip(&ramp_x) {
            *v *= ex * ey;
        }
    }
    fft2_square(&mut buf, n, inv);
    Array2::from_shape_fn((window, window), |(r, c)| {
        buf[(r + pad) * n + c + pad].re as f32
    })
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

/// Per-bead positions R_i and common per-plane translation s(k) with p_ik ≈ R_i + s(k) (robust medians,
/// gauge: s has zero median over planes).
#[allow(clippy::type_complexity)]
fn decompose(
    fits: &[Vec<Option<BeadFit>>],
    np: usize,
) -> (Vec<(f64, f64)>, Vec<Option<(f64, f64)>>) {
    let nb = fits.len();
    let mut r = vec![(0.0, 0.0); nb];
    let mut s: Vec<Option<(f64, f64)>> = vec![Some((0.0, 0.0)); np];
    for _ in 0..8 {
        for i in 0..nb {
            let (xs, ys): (Vec<f64>, Vec<f64>) = (0..np)
                .filter_map(|k| match (fits[i][k], s[k]) {
                    (Some(b), Some(sk)) => Some((b.x - sk.0, b.y - sk.1)),
                    _ => None,
                })
                .unzip();
            r[i] = if xs.is_empty() {
                (f64::NAN, f64::NAN)
            } else {
                (median(&xs), median(&ys))
            };
        }
        for (k, sk) in s.iter_mut().enumerate() {
            let (xs, ys): (Vec<f64>, Vec<f64>) = (0..nb)
                .filter_map(|i| fits[i][k].map(|b| (b.x - r[i].0, b.y - r[i].1)))
                .filter(|p| p.0.is_finite())
                .unzip();
            *sk = if xs.is_empty() {
                None
            } else {
                Some((median(&xs), median(&ys)))
            };
        }
    }
    (r, s)
}

/// Turning point (nm) of a translation curve: vertex of a quadratic fit along its principal direction.
fn turning_point(z: &[f64], s: &[Option<(f64, f64)>]) -> Result<(f64, (f64, f64)), CalibrateError> {
    let pts: Vec<(f64, f64, f64)> = z
        .iter()
        .zip(s)
        .filter_map(|(&zz, p)| p.map(|p| (zz, p.0, p.1)))
        .collect();
    if pts.len() < MIN_PLANES {
        return failed("too few planes with tracked beads to find the turning point");
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.1).sum::<f64>() / n,
        pts.iter().map(|p| p.2).sum::<f64>() / n,
    );
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &pts {
        let (dx, dy) = (p.1 - mx, p.2 - my);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    // Principal eigenvector of [[sxx, sxy], [sxy, syy]].
    let tr = sxx + syy;
    let det = sxx * syy - sxy * sxy;
    let lam = 0.5 * tr + (0.25 * tr * tr - det).max(0.0).sqrt();
    let (ux, uy) = if sxy.abs() > 1e-12 {
        let v = (lam - syy, sxy);
        let nv = v.0.hypot(v.1);
        (v.0 / nv, v.1 / nv)
    } else if sxx >= syy {
        (1.0, 0.0)
    } else {
        (0.0, 1.0)
    };
    let zs: Vec<f64> = pts.iter().map(|p| p.0).collect();
    let proj: Vec<f64> = pts.iter().map(|p| ux * p.1 + uy * p.2).collect();
    let q = Poly::fit(&zs, &proj, None, 2)
        .ok_or_else(|| CalibrateError::Failed("turning point fit".into()))?;
    let (c1, c2) = (q.coeffs[1], q.coeffs[2]);
    if c2.abs() < 1e-9 {
        return failed("the beads do not translate quadratically with z (no cubic phase mask?)");
    }
    let t = -c1 / (2.0 * c2);
    Ok((q.centre + q.scale * t, (ux, uy)))
}

fn nearest_index(z: &[f64], v: f64) -> usize {
    let mut best = 0;
    for (k, &zz) in z.iter().enumerate() {
        if (zz - v).abs() < (z[best] - v).abs() {
            best = k;
        }
    }
    best
}

fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s: Vec<f64> = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// θ folded into (−π/2, π/2].
fn wrap_theta(t: f64) -> f64 {
    let mut t = t % PI;
    if t <= -PI / 2.0 {
        t += PI;
    } else if t > PI / 2.0 {
        t -= PI;
    }
    t
}

/// Median of orientations modulo π (via doubled angles).
fn circular_median_pi(v: &[f64]) -> f64 {
    let (s, c) = v.iter().fold((0.0, 0.0), |(s, c), t| {
        (s + (2.0 * t).sin(), c + (2.0 * t).cos())
    });
    let mean = 0.5 * s.atan2(c);
    // Median of deviations around the circular mean.
    let dev: Vec<f64> = v.iter().map(|t| wrap_theta(t - mean)).collect();
    wrap_theta(mean + median(&dev))
}

/// Slope of a least-squares line through (x, y) pairs.
fn slope(p: &[(f64, f64)]) -> f64 {
    let n = p.len() as f64;
    if n < 2.0 {
        return f64::NAN;
    }
    let (mx, my) = (
        p.iter().map(|v| v.0).sum::<f64>() / n,
        p.iter().map(|v| v.1).sum::<f64>() / n,
    );
    let sxx: f64 = p.iter().map(|v| (v.0 - mx).powi(2)).sum();
    let sxy: f64 = p.iter().map(|v| (v.0 - mx) * (v.1 - my)).sum();
    sxy / sxx
}

/// Depth (nm) the profile's tables give for a disparity (nm) at reference position `(x, y)` (nm).
pub fn table_depth(profile: &Profile, x_nm: f64, y_nm: f64, disparity_nm: f64) -> f64 {
    profile
        .sections
        .z_of(&profile.z_table, x_nm, y_nm, disparity_nm)
        .z_nm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_spline_window_follows_the_psf_window_and_the_bead_spacing() {
        // Isolated beads: 2.5 × a 63 px PSF window, rounded up to odd.
        assert_eq!(default_spline_window(63, 104.0, 256), 159);
        assert_eq!(default_spline_window(63, f64::INFINITY, 256), 159);
        // Beads 40 px apart: 2.4 × 40 = 96 → 95 (the measured safe size there).
        assert_eq!(default_spline_window(63, 40.0, 256), 95);
        // Never below the PSF window, never beyond the channel (odd).
        assert_eq!(default_spline_window(63, 10.0, 256), 63);
        assert_eq!(default_spline_window(63, 500.0, 128), 127);
        assert_eq!(default_spline_window(31, 500.0, 64), 63);
    }

    #[test]
    fn min_bead_spacing_is_the_closest_pair_in_either_channel() {
        let beads = [
            [(0.0, 0.0), (100.0, 0.0)],
            [(50.0, 0.0), (150.0, 30.0)],
            [(0.0, 80.0), (100.0, 80.0)],
        ];
        // Channel 1: 50, 80, 94.3; channel 2: 58.3, 80, 71.6.
        assert!((min_bead_spacing_px(&beads) - 50.0).abs() < 1e-12);
        assert!(min_bead_spacing_px(&beads[..1]).is_infinite());
    }
}
