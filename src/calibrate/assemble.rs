//! The last step: the calibration summary and the profile assembled from what the steps computed, with its
//! content id and the predictions localisation needs (absolute centring, photometry of the Gaussian method).

use ndarray::Array2;

use crate::calibrate::beads::Beads;
use crate::calibrate::map::FocusMap;
use crate::calibrate::tables::DepthTables;
use crate::calibrate::track::SecondPass;
use crate::calibrate::{CalibrateParams, Fits, PsfStacks, ZAxis};
use crate::instrument::setup::Setup;
use crate::profile::beads::{BeadEntry, BeadStatus};
use crate::profile::channel_map::PiecewiseParts;
use crate::profile::spline::SplineModel;
use crate::profile::ztable::LateralTable;
use crate::profile::{
    CalibrationSummary, ChannelMaps, Fiducials, PrecisionModel, Profile, PsfInfo, PROFILE_SCHEMA,
};
use crate::util::geometry::Rect;

/// Everything the calibration steps computed.
pub(super) struct Calibrated {
    /// Frame size (width, height) px.
    pub(super) frame_size_px: (usize, usize),
    /// Channel regions in the frame.
    pub(super) rects: [Rect; 2],
    /// Depth of each plane (nm).
    pub(super) z: Vec<f64>,
    /// The beads found and the filters' counts.
    pub(super) beads: Beads,
    /// Side (px) of the PSF windows and each channel's origin in them (row, col px).
    pub(super) window: (usize, [(f64, f64); 2]),
    /// The second pass: in-focus PSFs, orientations, deconvolution planes.
    pub(super) second: SecondPass,
    /// The final fits of the beads tracked in both channels.
    pub(super) fits: [Fits; 2],
    /// Turning point of each channel (nm).
    pub(super) turning_points_nm: [f64; 2],
    /// Nominal focus (nm) and its plane.
    pub(super) focus: (f64, usize),
    /// PSF of each channel at every plane.
    pub(super) psf_stacks: PsfStacks,
    /// Spline PSF model, if the stacks allow one.
    pub(super) spline: Option<std::sync::Arc<SplineModel>>,
    /// Channel map at focus.
    pub(super) focus_map: FocusMap,
    /// Disparity direction (unit vector, channel-1 px axes).
    pub(super) disparity_dir: (f64, f64),
    /// Disparity → z tables.
    pub(super) depth: DepthTables,
    /// Lateral tables.
    pub(super) lateral: [LateralTable; 2],
    /// Precision model.
    pub(super) precision: PrecisionModel,
    /// Median widths per plane per channel (px).
    pub(super) widths: [Vec<(f64, f64)>; 2],
    /// Per-plane channel maps.
    pub(super) plane_maps: Vec<Option<PiecewiseParts>>,
}

/// The profile of a calibration of `setup` with `params` and `z_axis`; `source` = (file name, SHA-256) of the
/// stack, recorded in its metadata.
pub(super) fn profile(
    c: Calibrated,
    setup: &Setup,
    params: &CalibrateParams,
    z_axis: &ZAxis,
    source: (Option<String>, Option<String>),
) -> Profile {
    let pix = setup.pixel_size_nm;
    let np = c.z.len();
    let nbu = c.fits[0].len();
    let beads = bead_ledger(&c, pix);
    let fc = &c.fits;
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
    let (table, sec) = (c.depth.table, c.depth.sections);
    let sections_with_table = sec.tables.iter().filter(|t| t.is_some()).count();
    let tp = c.turning_points_nm;
    let (z_nom, k_f) = c.focus;
    let resp = c.depth.responsivity;
    let summary = CalibrationSummary {
        schema: PROFILE_SCHEMA.to_string(),
        id,
        beads_used: nbu,
        beads_detected: c.beads.detected,
        beads_paired: c.beads.paired,
        beads_rejected_edge: c.beads.rejected_edge,
        beads_rejected_neighbour: c.beads.rejected_neighbour,
        beads_rejected_aggregate: c.beads.rejected_aggregate,
        channel_focus_nm: tp,
        nominal_focus_nm: z_nom,
        focus_separation_nm: tp[1] - tp[0],
        responsivity_nm_per_nm: resp.abs(),
        responsivity_px_per_um: resp.abs() * 1000.0 / pix,
        usable_z_range_nm: [table.z_range_nm.0, table.z_range_nm.1],
        map_residual_nm: c.focus_map.residual_nm,
        map_loo_residual_nm: c.focus_map.loo_rms_px * pix,
        affine_loo_residual_nm: c.focus_map.affine_loo_rms_px * pix,
        map_model: c.focus_map.map.model_name(),
        map_loo_hull_nm: c.focus_map.loo_hull_rms_px * pix,
        map_candidates: c.focus_map.candidates.clone(),
        lut_residual_nm: c.depth.lut_residual_nm,
        lut_slope: c.depth.lut_slope,
        z_table_curve: table.curve.describe(),
        sections_with_table,
        planes: np,
        model_lateral_offset_nm: None,
        intensity_scale: None,
        warnings: Vec::new(),
        beads,
    };
    let mut summary = summary;
    summary.warnings = super::warnings::warnings(&summary);
    let created = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (window, origins) = c.window;
    let map = &c.focus_map.map;
    let psf_focus: Vec<Array2<f32>> = c.second.psf_focus;
    let mut profile = Profile {
        schema: PROFILE_SCHEMA.to_string(),
        summary,
        ckm_version: env!("CARGO_PKG_VERSION").to_string(),
        created_unix_s: created,
        source_file: source.0,
        source_sha256: source.1,
        params: serde_json::to_value(params).unwrap_or(serde_json::Value::Null),
        setup: setup.clone(),
        frame_size_px: c.frame_size_px,
        rects: c.rects,
        z_nm: c.z,
        psf: PsfInfo {
            window_px: window,
            origin_px: origins,
            deconvolution_plane: c.second.deconv_plane,
            nsr: params.nsr,
            fit_window_px: params.fit_window_px,
        },
        maps: ChannelMaps {
            focus_plane: k_f,
            affine: *map.global(),
            piecewise: c.focus_map.piecewise.to_parts(),
            smooth: c.focus_map.smooth.clone(),
            disparity_dir: c.disparity_dir,
        },
        z_table: table,
        sections: sec,
        lateral: c.lateral,
        fit_theta_rad: c.second.theta,
        widths_px: c.widths,
        precision: c.precision,
        fiducials: Fiducials {
            focus_positions_px: c
                .focus_map
                .fiducials
                .iter()
                .map(|[a, b]| [a.0, a.1, b.0, b.1])
                .collect(),
        },
        psf_focus,
        psf_stacks: c.psf_stacks,
        plane_maps: c.plane_maps,
        fiducial_rows,
        spline: c.spline,
    };
    // Absolute centring predicted from the PSF model (a failure leaves it unknown rather than failing).
    profile.summary.model_lateral_offset_nm =
        crate::localize::model_lateral_offset_nm(&profile).ok();
    // Photometry of the Gaussian method from the calibrated PSFs (a failure leaves it to be computed on load).
    profile.summary.intensity_scale = crate::localize::intensity_scale(&profile).ok();
    profile
}

/// The bead ledger of the summary: the filters' and the tracking's decisions (`c.beads.ledger`) with the
/// focus map's leave-one-out errors and the tables' depth errors of each used bead (nm, `pix` nm per px).
fn bead_ledger(c: &Calibrated, pix: f64) -> Vec<BeadEntry> {
    let mut ledger = c.beads.ledger.clone();
    let by_fiducial: Vec<Option<usize>> = {
        let mut v = vec![None; c.fits[0].len()];
        for (li, b) in ledger.iter().enumerate() {
            if let Some(f) = b.fiducial.filter(|&f| f < v.len()) {
                v[f] = Some(li);
            }
        }
        v
    };
    let mut in_map = vec![false; c.fits[0].len()];
    for &(f, err_px, interior, affine_px) in &c.focus_map.bead_loo {
        let Some(li) = by_fiducial.get(f).copied().flatten() else {
            continue;
        };
        in_map[f] = true;
        let b = &mut ledger[li];
        b.map_loo_nm = err_px.is_finite().then_some(err_px * pix);
        b.map_loo_interior = Some(interior);
        b.affine_loo_nm = affine_px.filter(|e| e.is_finite()).map(|e| e * pix);
    }
    for (f, li) in by_fiducial.iter().enumerate() {
        let Some(li) = *li else { continue };
        ledger[li].z_rms_nm = c.depth.bead_z_rms_nm.get(f).copied().flatten();
        if !in_map[f] && ledger[li].status == BeadStatus::Used {
            ledger[li].status = BeadStatus::NoFocus;
        }
    }
    ledger
}
