//! Step 10: the precision model — scale factors between the fitter's reported errors and the scatter of the
//! beads between consecutive planes (differences remove the bead position and most systematics), so that
//! localisation can report calibrated uncertainties — and the beads' median widths per plane.

use crate::calibrate::focus::Shifts;
use crate::calibrate::stats::median;
use crate::calibrate::tables::Disparity;
use crate::calibrate::Fits;
use crate::profile::ztable::ZTable;
use crate::profile::PrecisionModel;

/// The precision model of the beads `fits` (translations `shifts`, planes at depths `z`) and of their
/// disparities `d` against the table `table`; `pix`: pixel size (nm).
pub(super) fn precision_model(
    fits: &[Fits; 2],
    shifts: &[Shifts; 2],
    d: &Disparity<'_>,
    table: &ZTable,
    z: &[f64],
    pix: f64,
) -> PrecisionModel {
    let np = z.len();
    let nbu = fits[0].len();
    let mut lat_scale = [1.0; 2];
    let mut lat_sigma: [Vec<f64>; 2] = [vec![f64::NAN; np], vec![f64::NAN; np]];
    for c in 0..2 {
        let mut num = Vec::new();
        let mut den = Vec::new();
        let mut per_k: Vec<Vec<f64>> = vec![Vec::new(); np];
        for i in 0..nbu {
            for k in 0..np - 1 {
                if let (Some(a), Some(b), Some(sa), Some(sb)) = (
                    fits[c][i][k],
                    fits[c][i][k + 1],
                    shifts[c][k],
                    shifts[c][k + 1],
                ) {
                    let dx = (b.x - sb.0) - (a.x - sa.0);
                    let dy = (b.y - sb.1) - (a.y - sa.1);
                    num.push(0.5 * (dx * dx + dy * dy) / 2.0);
                    den.push(0.5 * (a.ex * a.ex + a.ey * a.ey + b.ex * b.ex + b.ey * b.ey) / 2.0);
                    per_k[k].push(0.5 * (dx * dx + dy * dy) / 2.0);
                }
            }
        }
        let n = num.iter().sum::<f64>();
        let dd = den.iter().sum::<f64>();
        if dd > 0.0 && n > 0.0 {
            lat_scale[c] = (n / dd).sqrt();
        }
        for k in 0..np {
            if per_k[k].len() >= 3 {
                lat_sigma[c][k] = (per_k[k].iter().sum::<f64>() / per_k[k].len() as f64).sqrt();
            }
        }
    }
    PrecisionModel {
        lateral_scale: lat_scale,
        disparity_scale: disparity_scale(fits, d, table, z, pix),
        lateral_sigma_px: lat_sigma,
    }
}

/// Scale of the propagated disparity error: the scatter of consecutive-plane disparity differences about the
/// table's expected change over the reported errors along the disparity direction (1 if undefined).
fn disparity_scale(
    fits: &[Fits; 2],
    d: &Disparity<'_>,
    table: &ZTable,
    z: &[f64],
    pix: f64,
) -> f64 {
    let u = d.u;
    let mut num = 0.0;
    let mut den = 0.0;
    for i in 0..fits[0].len() {
        for k in 0..z.len() - 1 {
            if let (Some(a), Some(b)) = (d.signed_nm(i, k), d.signed_nm(i, k + 1)) {
                let expected = table.curve.eval(z[k + 1]) - table.curve.eval(z[k]);
                let diff = (b - a - expected) / pix;
                num += diff * diff / 2.0;
                let e = |k: usize| -> f64 {
                    let f1 =
                        fits[0][i][k].map_or(0.0, |f| (u.0 * f.ex).powi(2) + (u.1 * f.ey).powi(2));
                    let f2 =
                        fits[1][i][k].map_or(0.0, |f| (u.0 * f.ex).powi(2) + (u.1 * f.ey).powi(2));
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
}

/// Median fitted widths (σx, σy px) of each channel's beads per plane (`np` planes); NaN where none.
pub(super) fn widths(fits: &[Fits; 2], np: usize) -> [Vec<(f64, f64)>; 2] {
    let mut widths: [Vec<(f64, f64)>; 2] = [Vec::new(), Vec::new()];
    for c in 0..2 {
        for k in 0..np {
            let sx: Vec<f64> = fits[c].iter().filter_map(|f| f[k].map(|b| b.sx)).collect();
            let sy: Vec<f64> = fits[c].iter().filter_map(|f| f[k].map(|b| b.sy)).collect();
            widths[c].push(if sx.is_empty() {
                (f64::NAN, f64::NAN)
            } else {
                (median(&sx), median(&sy))
            });
        }
    }
    widths
}
