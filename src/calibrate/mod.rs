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
//!    deconvolve and fit again with θ fixed to the calibrated orientation. **6b.** Re-position every bead at
//!    every plane against that plane's PSF solved jointly from all its beads (`joint_psf.rs`: least squares
//!    over the whole plane, so neighbours' light does not stay in the template) on the raw plane with all
//!    other beads' models subtracted (`refine.rs`: the neighbours' halos no longer pull the positions the
//!    maps and tables are built from);
//!    build the PSF stacks of every plane from the beads tracked in both channels (solved jointly the same
//!    way, so the stacks and the spline built from them hold no neighbours' light).
//! 7. **Channel map** at the nominal focus: bead positions averaged over the planes within
//!    `focus_average_nm` (after removing the common translation), a global affine and a piecewise-affine map
//!    over their Delaunay triangulation; per-plane re-localisation residual, leave-one-out residuals for both.
//! 8. **Disparity → z**: signed disparity `u·(p₂ − F(p₁))` along the calibrated direction `u`; per-plane means
//!    fitted by a polynomial chosen by cross-validation, inverted over the usable range; per-section tables.
//! 9. **Lateral tables**: each channel's translation versus z relative to its turning point (thesis `D_xy±`).
//! 10. **Precision model**: scale factors between the fitter's reported errors and the scatter of
//!     consecutive planes, so localisation reports calibrated uncertainties.
//!
//! Each step has its file: `beads.rs` (1–2), `psf.rs` (3 and the PSF stacks of 6), `track.rs` (4 and 6),
//! `joint_psf.rs` and `refine.rs` (6b), `focus.rs` (5), `map.rs` (7), `tables.rs` (8–9), `precision.rs` (10) and `assemble.rs` (the summary and
//! the profile), with `stats.rs` for the small statistics they share; [`calibrate`] calls them in this order
//! and reports its progress by [`Stage`]. The bead fits the steps pass along are `BeadFit`s, per bead per
//! plane.

// Parallel per-bead / per-plane arrays are indexed together throughout; iterator chains would obscure that.
#![allow(clippy::needless_range_loop)]

mod assemble;
mod beads;
mod centre;
mod focus;
mod joint_psf;
mod map;
mod precision;
mod psf;
mod refine;
mod stats;
mod tables;
mod track;
pub mod warnings;

use ndarray::Array2;
use serde::{Deserialize, Serialize};

use crate::instrument::camera::Camera;
use crate::instrument::setup::Setup;
use crate::profile::beads::BeadStatus;
use crate::profile::ztable::{default_table_specs, CurveSpec};
use crate::profile::Profile;
use crate::util::geometry::Rect;

pub use centre::model_energy_in_window;
pub use psf::NEIGHBOUR_PASSES;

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
    /// Position x (px).
    x: f64,
    /// Position y (px).
    y: f64,
    /// Width along the fit's first axis (px).
    sx: f64,
    /// Width along the fit's second axis (px).
    sy: f64,
    /// Orientation (rad).
    theta: f64,
    /// Amplitude (deconvolved photoelectrons per pixel).
    amp: f64,
    /// Reported standard error of x (px).
    ex: f64,
    /// Reported standard error of y (px).
    ey: f64,
}

/// One channel's bead fits, per bead per plane (`None` where the bead was not tracked).
type Fits = Vec<Vec<Option<BeadFit>>>;

/// Fewest planes of a calibration stack, and of the curves fitted through it.
const MIN_PLANES: usize = 5;

/// Calibrate from a stack of frames (ADU, full frames, rows = y).
///
/// `source` = (file name, SHA-256) of the stack, recorded in the profile's metadata.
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
    let Checked { z, rects, camera } = check_input(setup, frames, z_axis, params)?;
    let pix = setup.pixel_size_nm;
    let np = frames.len();
    let (cw, ch) = (rects[0].width, rects[0].height);
    let z_range = (
        z.iter().copied().fold(f64::INFINITY, f64::min),
        z.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );

    // 1. Photoelectrons per channel.
    let chans = beads::to_channels(&camera, frames, &rects)?;
    progress(Stage::Load, np, np);

    // 2. Beads in the middle plane: model-PSF matched filter, candidates, cross-channel pairing, filters.
    let window = beads::psf_window(setup, params, cw.min(ch))?;
    check_spline_window(params, window, cw.min(ch))?;
    let mut beads = beads::find_beads(setup, &chans, &z, z_range, (cw, ch), window, params)?;
    let spline_window = params.spline_window_px.unwrap_or_else(|| {
        psf::default_spline_window(
            window,
            beads::min_bead_spacing_px(&beads.positions),
            cw.min(ch),
        )
    });

    // Every window on the PSF's bulk (its light lies far to one side of the bead), per channel.
    let origins = centre::bulk_origins(setup, window, beads.linear)?;
    let spline_origins = if spline_window > window {
        centre::bulk_origins(setup, spline_window, beads.linear)?
    } else {
        origins
    };

    // 3.–4. Pass 1: PSF from the middle plane at the candidate positions, deconvolve, track and fit (free θ).
    let first = track::first_pass(&chans, &beads.positions, window, origins, params, progress)?;

    // 5. Turning points from pass 1.
    let tp = [
        focus::channel_focus(&z, &first[0])?.0,
        focus::channel_focus(&z, &first[1])?.0,
    ];

    // 6. Pass 2: PSF at each channel's turning point, θ fixed; the beads tracked in both channels; the final
    // translations and turning points; the PSF stacks and the spline model.
    let second = track::second_pass(&chans, &z, tp, &first, window, origins, params, progress)?;
    // 6b. Positions free of the neighbours' light against each plane's PSF, every bead tracked in a channel
    // modelled (also those the other channel lost), then the beads tracked in both and their stacks.
    let mut tracked = second.fits.clone();
    for c in 0..2 {
        let stack = joint_psf::clean_stack(&chans[c], &tracked[c], window, origins[c]);
        refine::refine_positions(&chans[c], &mut tracked[c], &stack, origins[c]);
    }
    let (fits, used) = track::tracked_in_both(&tracked, np)?;
    for (j, &li) in beads.ledger_of.iter().enumerate() {
        beads.ledger[li].planes_tracked = track::planes_in_both(&tracked, j);
        beads.ledger[li].fiducial = used.iter().position(|&u| u == j);
        if beads.ledger[li].fiducial.is_none() {
            beads.ledger[li].status = BeadStatus::Lost;
        }
    }
    let mut psf_stacks: PsfStacks = Vec::new();
    for c in 0..2 {
        psf_stacks.push(joint_psf::clean_stack(
            &chans[c], &fits[c], window, origins[c],
        ));
        progress(Stage::PsfStacks, c + 1, 2);
    }
    let (tp0, shift0) = focus::channel_focus(&z, &fits[0])?;
    let (tp1, shift1) = focus::channel_focus(&z, &fits[1])?;
    let (tp, shifts) = ([tp0, tp1], [shift0, shift1]);
    let z_nom = 0.5 * (tp[0] + tp[1]);
    let k_f = stats::nearest_index(&z, z_nom);
    // Each spline plane sums to the light its window holds at that plane's defocus in its channel.
    let (sw, so) = if spline_window > window {
        (spline_window, spline_origins)
    } else {
        (window, origins)
    };
    let defocus: [Vec<f64>; 2] = [
        z.iter().map(|&zk| zk - tp0).collect(),
        z.iter().map(|&zk| zk - tp1).collect(),
    ];
    let spline_energy =
        centre::window_energy(setup, sw, so, beads.linear, [&defocus[0], &defocus[1]])?;
    let spline = psf::spline_model(
        &chans,
        &fits,
        &z,
        k_f,
        &psf_stacks,
        (window, origins),
        (spline_window, spline_origins),
        &spline_energy,
    );

    // 7. Channel map at the nominal focus from positions averaged over nearby planes.
    let focus_map = map::focus_map(&fits, &shifts, &z, k_f, params.focus_average_nm, pix)?;

    // 8. Disparity → z tables, global and per section.
    let disparity = tables::Disparity::new(&fits, &focus_map.map, &z, pix)?;
    let depth = tables::depth_tables(&disparity, &z, z_range, z_nom, k_f, (cw, ch), params)?;

    // 9. Lateral tables relative to each channel's turning point.
    let lateral = tables::lateral_tables(&z, &shifts, tp)?;

    // 10. Precision model from consecutive planes; widths and per-plane maps.
    let precision = precision::precision_model(&fits, &shifts, &disparity, &depth.table, &z, pix);
    let disparity_dir = disparity.u;
    let widths = precision::widths(&fits, np);
    let plane_maps = map::plane_maps(&fits, np);
    progress(Stage::Tables, 1, 1);

    let (fh, fw) = frames[0].dim();
    let calibrated = assemble::Calibrated {
        frame_size_px: (fw, fh),
        rects,
        z,
        beads,
        window: (window, origins),
        second,
        fits,
        turning_points_nm: tp,
        focus: (z_nom, k_f),
        psf_stacks,
        spline,
        focus_map,
        disparity_dir,
        depth,
        lateral,
        precision,
        widths,
        plane_maps,
    };
    Ok(assemble::profile(calibrated, setup, params, z_axis, source))
}

/// The checked input of a calibration.
struct Checked {
    /// Depth of each plane (nm).
    z: Vec<f64>,
    /// The channel regions of the frames.
    rects: [Rect; 2],
    /// The setup's camera.
    camera: Camera,
}

/// Check the stack, the options and the z axis before any work.
fn check_input(
    setup: &Setup,
    frames: &[Array2<f32>],
    z_axis: &ZAxis,
    params: &CalibrateParams,
) -> Result<Checked, CalibrateError> {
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
    Ok(Checked { z, rects, camera })
}

/// The spline window asked for (checked before any work; the default is chosen once the beads are found):
/// odd, at least the PSF window `window` and at most the smaller channel side `channel_px`.
fn check_spline_window(
    params: &CalibrateParams,
    window: usize,
    channel_px: usize,
) -> Result<(), CalibrateError> {
    if let Some(w) = params.spline_window_px {
        if !(w % 2 == 1 && w >= window && w <= channel_px) {
            return input(format!(
                "--spline-window-px must be odd, ≥ the PSF window ({window} px) and ≤ the channel \
                 ({channel_px} px), got {w}"
            ));
        }
    }
    Ok(())
}

/// Depth (nm) the profile's tables give for a disparity (nm) at reference position `(x, y)` (nm).
pub fn table_depth(profile: &Profile, x_nm: f64, y_nm: f64, disparity_nm: f64) -> f64 {
    profile
        .sections
        .z_of(&profile.z_table, x_nm, y_nm, disparity_nm)
        .z_nm
}

#[cfg(test)]
mod tests;
