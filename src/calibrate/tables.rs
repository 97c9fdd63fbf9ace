//! Steps 8–9: the disparity → z tables and the lateral tables.
//!
//! The signed disparity of a bead is `u·(p₂ − F(p₁))` along the calibrated direction `u`, with `F` the channel
//! map at focus. Its per-plane means are fitted by a curve chosen by cross-validation and inverted over the
//! usable range, globally and per field section. The lateral tables hold each channel's translation versus
//! z relative to its turning point (thesis `D_xy±`).

use crate::calibrate::focus::Shifts;
use crate::calibrate::stats::slope;
use crate::calibrate::{failed, CalibrateError, CalibrateParams, Fits, MIN_PLANES};
use crate::profile::map_model::ChannelMap;
use crate::profile::ztable::{
    default_table_specs, fit_table, select_curve, Curve, CurveSpec, LateralTable, SectionTables,
    ZTable,
};

/// The beads' disparities: channel 2's position minus the focus map's image of channel 1's.
pub(super) struct Disparity<'a> {
    fits: &'a [Fits; 2],
    map: &'a ChannelMap,
    /// Unit vector (channel-1 px axes) of the disparity direction, oriented so that disparity grows with z.
    pub(super) u: (f64, f64),
    pix: f64,
}

/// Disparity vector (px) of bead `i` at plane `k`, if it was fitted there in both channels.
fn disparity_vector(fits: &[Fits; 2], map: &ChannelMap, i: usize, k: usize) -> Option<(f64, f64)> {
    let a = fits[0][i][k]?;
    let b = fits[1][i][k]?;
    let m = map.apply(a.x, a.y);
    Some((b.x - m.x, b.y - m.y))
}

impl<'a> Disparity<'a> {
    /// The disparities of the beads `fits` under the focus map `map` (planes at depths `z`, pixel size
    /// `pix` nm); the direction is the regression slope on z of the per-plane mean disparity vector.
    ///
    /// # Errors
    /// Too few planes with beads in both channels; a disparity that does not change with z.
    pub(super) fn new(
        fits: &'a [Fits; 2],
        map: &'a ChannelMap,
        z: &[f64],
        pix: f64,
    ) -> Result<Self, CalibrateError> {
        let np = z.len();
        let nbu = fits[0].len();
        let mut mean_d: Vec<Option<(f64, f64)>> = vec![None; np];
        for (k, md) in mean_d.iter_mut().enumerate() {
            let v: Vec<(f64, f64)> = (0..nbu)
                .filter_map(|i| disparity_vector(fits, map, i, k))
                .collect();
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
            return failed(
                "the disparity does not change with z (no cubic mask or no focus offset?)",
            );
        }
        Ok(Disparity {
            fits,
            map,
            u: (gx / gn, gy / gn),
            pix,
        })
    }

    /// Signed disparity (nm) of bead `i` at plane `k` along the direction, if fitted there in both channels.
    pub(super) fn signed_nm(&self, i: usize, k: usize) -> Option<f64> {
        let u = self.u;
        disparity_vector(self.fits, self.map, i, k).map(|(dx, dy)| (u.0 * dx + u.1 * dy) * self.pix)
    }

    /// Depths and mean signed disparities (nm) of the planes where at least half of `beads` have one.
    fn per_plane_mean(&self, beads: &[usize], z: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let mut zz = Vec::new();
        let mut dd = Vec::new();
        for k in 0..z.len() {
            let v: Vec<f64> = beads.iter().filter_map(|&i| self.signed_nm(i, k)).collect();
            if !v.is_empty() && v.len() * 2 >= beads.len() {
                zz.push(z[k]);
                dd.push(v.iter().sum::<f64>() / v.len() as f64);
            }
        }
        (zz, dd)
    }
}

/// The disparity → z tables and how well they reproduce the calibration depths.
pub(super) struct DepthTables {
    /// Global table.
    pub(super) table: ZTable,
    /// Per-section tables over the reference channel's field.
    pub(super) sections: SectionTables,
    /// d disparity / d z at the nominal focus (nm per nm, signed).
    pub(super) responsivity: f64,
    /// RMS depth error of the tables on the calibration beads over the usable range (nm).
    pub(super) lut_residual_nm: f64,
    /// Slope of table depth versus true depth on the calibration beads.
    pub(super) lut_slope: f64,
    /// Per bead: RMS depth error of the tables over the usable range (nm; `None` if never measured there).
    pub(super) bead_z_rms_nm: Vec<Option<f64>>,
}

/// Step 8: the global and per-section disparity tables of the beads `d` (planes at depths `z` spanning
/// `z_range`, nominal focus `z_nom` nm at plane `k_f`, channel regions of `channel_px` (width, height)).
///
/// # Errors
/// No monotone disparity → z relation.
pub(super) fn depth_tables(
    d: &Disparity<'_>,
    z: &[f64],
    z_range: (f64, f64),
    z_nom: f64,
    k_f: usize,
    channel_px: (usize, usize),
    params: &CalibrateParams,
) -> Result<DepthTables, CalibrateError> {
    let nbu = d.fits[0].len();
    let all: Vec<usize> = (0..nbu).collect();
    let (zz, dd) = d.per_plane_mean(&all, z);
    // The table needs d increasing with z; z may be given decreasing.
    let table = fit_table(
        &zz,
        &dd,
        &params.table_specs,
        z_nom,
        z_range.0,
        z_range.1,
        0.2,
    )
    .ok_or_else(|| CalibrateError::Failed("no monotone disparity → z relation found".into()))?;
    // Responsivity: slope of a straight line through the per-plane mean disparity within ±2 µm of the nominal
    // focus (the table's local derivative carries the deconvolution ripple of a few nm).
    let near: Vec<(f64, f64)> = zz
        .iter()
        .zip(&dd)
        .filter(|(z0, _)| (**z0 - z_nom).abs() <= 2000.0)
        .map(|(a, b)| (*a, *b))
        .collect();
    let responsivity = if near.len() >= 5 {
        slope(&near)
    } else {
        table.curve.deriv(z_nom)
    };
    // Reference position (nm) of each bead: its channel-1 fit at the focus plane, else its first fit.
    let pix = d.pix;
    let bead_ref: Vec<(f64, f64)> = (0..nbu)
        .map(|i| {
            let b = d.fits[0][i][k_f].or_else(|| d.fits[0][i].iter().flatten().next().copied());
            b.map_or((f64::NAN, f64::NAN), |b| (b.x * pix, b.y * pix))
        })
        .collect();
    let sections = section_tables(d, z, &table, z_nom, &bead_ref, channel_px, params);
    let (lut_residual_nm, lut_slope, bead_z_rms_nm) =
        lut_residual(d, z, &table, &sections, &bead_ref);
    Ok(DepthTables {
        table,
        sections,
        responsivity,
        lut_residual_nm,
        bead_z_rms_nm,
        lut_slope,
    })
}

/// Per-section tables over the reference channel's field: the global curve refitted on the beads whose
/// reference position `bead_ref` (nm) falls in each section, where there are enough of them.
fn section_tables(
    d: &Disparity<'_>,
    z: &[f64],
    table: &ZTable,
    z_nom: f64,
    bead_ref: &[(f64, f64)],
    (cw, ch): (usize, usize),
    params: &CalibrateParams,
) -> SectionTables {
    let (sx_n, sy_n) = params.sections;
    let field = (cw as f64 * d.pix, ch as f64 * d.pix);
    let mut sec = SectionTables {
        grid: (sx_n.max(1), sy_n.max(1)),
        field_nm: field,
        tables: Vec::new(),
        beads: Vec::new(),
    };
    for s_idx in 0..sec.grid.0 * sec.grid.1 {
        let members: Vec<usize> = (0..bead_ref.len())
            .filter(|&i| {
                bead_ref[i].0.is_finite() && sec.section_of(bead_ref[i].0, bead_ref[i].1) == s_idx
            })
            .collect();
        sec.beads.push(members.len());
        let t = if members.len() >= params.min_beads_per_section {
            let (zs, ds) = d.per_plane_mean(&members, z);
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
    sec
}

/// RMS error (nm) and slope of the tables' depths against the true depths of the calibration beads over the
/// usable range, and each bead's own RMS error (nm).
fn lut_residual(
    d: &Disparity<'_>,
    z: &[f64],
    table: &ZTable,
    sec: &SectionTables,
    bead_ref: &[(f64, f64)],
) -> (f64, f64, Vec<Option<f64>>) {
    let (ulo, uhi) = table.z_range_nm;
    let (mut sum2, mut n) = (0.0, 0usize);
    let mut pairs_zt = Vec::new();
    let mut per_bead = Vec::with_capacity(bead_ref.len());
    for i in 0..bead_ref.len() {
        let (mut b2, mut bn) = (0.0, 0usize);
        for k in 0..z.len() {
            if z[k] < ulo || z[k] > uhi {
                continue;
            }
            if let Some(dn) = d.signed_nm(i, k) {
                let r = sec.z_of(table, bead_ref[i].0, bead_ref[i].1, dn);
                if r.z_nm.is_finite() {
                    b2 += (r.z_nm - z[k]).powi(2);
                    bn += 1;
                    pairs_zt.push((z[k], r.z_nm));
                }
            }
        }
        sum2 += b2;
        n += bn;
        per_bead.push((bn > 0).then(|| (b2 / bn as f64).sqrt()));
    }
    let lut_residual_nm = (sum2 / n.max(1) as f64).sqrt();
    (lut_residual_nm, slope(&pairs_zt), per_bead)
}

/// Step 9: each channel's translation `shifts` versus z (planes at depths `z`) as a curve chosen by
/// cross-validation, offset to zero at its turning point `tp` (nm).
///
/// # Errors
/// A curve that cannot be fitted.
pub(super) fn lateral_tables(
    z: &[f64],
    shifts: &[Shifts; 2],
    tp: [f64; 2],
) -> Result<[LateralTable; 2], CalibrateError> {
    let table = |c: usize| -> Result<LateralTable, CalibrateError> {
        let (zs, sxs, sys): (Vec<f64>, Vec<f64>, Vec<f64>) = {
            let mut a = (Vec::new(), Vec::new(), Vec::new());
            for k in 0..z.len() {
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
        Ok(LateralTable {
            x: px,
            y: py,
            turning_point_nm: tp[c],
        })
    };
    Ok([table(0)?, table(1)?])
}
