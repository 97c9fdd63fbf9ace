//! Warnings of a calibration: what its user should know before trusting the profile, each a sentence with
//! what to do, stored in the summary (`CalibrationSummary::warnings`) and printed by `ckm calibrate` and
//! `ckm calibration show`.

use crate::profile::CalibrationSummary;

/// Fewer beads than this and the channel map, its leave-one-out error and the disparity table rest on too
/// few points to be trusted (a piecewise-affine or thin-plate map needs beads around every field point).
pub const MIN_BEADS: usize = 10;

/// Depth error (nm) that a channel-map error may cost through the disparity responsivity before a warning:
/// the axial precision of a bright emitter (a few thousand photons) is about this, so a larger map error
/// dominates it.
pub const MAP_Z_ERROR_WARN_NM: f64 = 100.0;

/// The channel map's extrapolation is flagged when its leave-one-out error on the beads' hull exceeds the
/// interior one by this factor (and costs more than [`MAP_Z_ERROR_WARN_NM`] of depth).
pub const HULL_FACTOR: f64 = 3.0;

/// The warnings of a calibration with summary `s`; empty when there is nothing to say.
pub fn warnings(s: &CalibrationSummary) -> Vec<String> {
    let mut out = Vec::new();
    let lost = s.beads_rejected_neighbour;
    if lost > 0 && 2 * lost > s.beads_used {
        out.push(format!(
            "crowded slide: {lost} of {} paired beads were rejected because a neighbour's PSF overlaps \
             theirs ({} used); their positions would be biased. Use a sparser bead slide (beads further \
             apart than the PSF window), or image more fields and calibrate on the sparsest",
            s.beads_paired, s.beads_used
        ));
    }
    if s.beads_used < MIN_BEADS {
        out.push(format!(
            "only {} beads used (fewer than {MIN_BEADS}): the channel map, its leave-one-out error and \
             the disparity table rest on few points. Image a slide with more beads spread over the whole \
             field",
            s.beads_used
        ));
    }
    let r = s.responsivity_nm_per_nm;
    let z_of = |map_nm: f64| {
        if r.is_finite() && r > 0.0 && map_nm.is_finite() {
            map_nm / r
        } else {
            f64::NAN
        }
    };
    let z_in = z_of(s.map_loo_residual_nm);
    if z_in > MAP_Z_ERROR_WARN_NM {
        out.push(format!(
            "the channel map's leave-one-out error, {:.1} nm ({}), costs ≈ {z_in:.0} nm of depth error \
             through the disparity responsivity ({r:.3} nm/nm), more than the axial precision of a bright \
             emitter. Calibrate with more beads spread evenly over the field, or a sparser slide if many \
             beads were rejected or overlap",
            s.map_loo_residual_nm, s.map_model
        ));
    }
    let z_hull = z_of(s.map_loo_hull_nm);
    if z_hull > MAP_Z_ERROR_WARN_NM && s.map_loo_hull_nm > HULL_FACTOR * s.map_loo_residual_nm {
        out.push(format!(
            "the channel map extrapolates poorly: {:.1} nm leave-one-out error on the beads' hull \
             (≈ {z_hull:.0} nm of depth) against {:.1} nm inside. Localisations near the field's edges, \
             outside the beads, have larger z errors; calibrate with beads out to the field's edges",
            s.map_loo_hull_nm, s.map_loo_residual_nm
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary() -> CalibrationSummary {
        serde_json::from_value(serde_json::json!({
            "schema": "x", "id": "x", "beads_used": 20, "beads_detected": [22, 22], "beads_paired": 21,
            "beads_rejected_edge": 1, "beads_rejected_neighbour": 0, "beads_rejected_aggregate": 0,
            "channel_focus_nm": [-3850.0, 3850.0], "nominal_focus_nm": 0.0, "focus_separation_nm": 7700.0,
            "responsivity_nm_per_nm": 0.155, "responsivity_px_per_um": 1.41,
            "usable_z_range_nm": [-8000.0, 8000.0], "map_residual_nm": 2.0, "map_loo_residual_nm": 4.0,
            "affine_loo_residual_nm": 20.0, "map_model": "polynomial-2", "map_loo_hull_nm": 6.0,
            "lut_residual_nm": 30.0, "lut_slope": 1.0, "z_table_curve": "poly 5",
            "sections_with_table": 4, "planes": 161
        }))
        .expect("summary")
    }

    #[test]
    fn a_good_calibration_has_no_warnings_and_each_problem_its_own() {
        let good = summary();
        assert!(warnings(&good).is_empty(), "{:?}", warnings(&good));
        // Crowded: more beads lost to neighbours than half the used ones.
        let mut s = summary();
        s.beads_rejected_neighbour = 11;
        let w = warnings(&s);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].starts_with("crowded slide: 11 of 21"), "{w:?}");
        // Sparse.
        let mut s = summary();
        s.beads_used = MIN_BEADS - 1;
        let w = warnings(&s);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("only 9 beads"), "{w:?}");
        // A map error of 28 nm at 0.155 nm/nm is ≈ 181 nm of depth; the hull (40 nm) is not 3× worse.
        let mut s = summary();
        s.map_loo_residual_nm = 28.0;
        s.map_loo_hull_nm = 40.0;
        let w = warnings(&s);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("≈ 181 nm of depth"), "{w:?}");
        // Poor extrapolation only.
        let mut s = summary();
        s.map_loo_hull_nm = 30.0;
        let w = warnings(&s);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("extrapolates poorly"), "{w:?}");
        // Unknown responsivity: no depth-based warning, no panic.
        let mut s = summary();
        s.responsivity_nm_per_nm = f64::NAN;
        s.map_loo_residual_nm = 500.0;
        assert!(warnings(&s).is_empty());
    }
}
