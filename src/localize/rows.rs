//! The rows step: a frame's table rows from its estimates and the fitter's results ([`RowFit`]), a fit
//! written over its estimate's row with the status column's [`RowStatus`].

use crate::io::table::{Localization, RowStatus};
use crate::localize::fit::{EmitterFit, FitStatus, RowFit};

/// Replace `estimates` (the frame's estimates, then those the fitter added) by the rows of `rows`, in order:
/// each its estimate with its fits written over it ([`write_fit`]).
pub(super) fn write_rows(estimates: &mut Vec<Localization>, rows: &[RowFit]) {
    for (k, r) in rows.iter().enumerate() {
        // In place: the rows take their estimates in increasing order, none before its own position.
        debug_assert!(r.estimate >= k);
        let mut row = estimates[r.estimate].clone();
        for f in r.fits.iter().flatten() {
            write_fit(&mut row, f);
        }
        estimates[k] = row;
    }
    estimates.truncate(rows.len());
}

/// Write fit `f` over `row`: position, z, photons, background, χ² (deviance) and uncertainties, and the
/// status — [`RowStatus::ModelFlag`] when the fit's model check failed, [`RowStatus::MaxIterations`] at its
/// iteration limit, [`RowStatus::Converged`] for a row whose estimate had its z clamped or hit the
/// iteration limit (the fit converged inside the model's range), the row's own otherwise. A fit that failed
/// keeps the estimate with [`RowStatus::MleFailed`].
pub(super) fn write_fit(row: &mut Localization, f: &EmitterFit) {
    match f.status {
        FitStatus::Converged | FitStatus::MaxIterations => {
            row.x_nm = f.x_nm;
            row.y_nm = f.y_nm;
            row.z_nm = f.z_nm;
            row.intensity = f.intensity;
            row.offset = f.offset;
            row.chi2 = f.chi2;
            let (ux, uy) = (f.uncertainty_x_nm, f.uncertainty_y_nm);
            row.uncertainty_x_nm = ux;
            row.uncertainty_y_nm = uy;
            row.uncertainty_xy_nm = (0.5 * (ux * ux + uy * uy)).sqrt();
            row.uncertainty_z_nm = f.uncertainty_z_nm;
            if f.flagged {
                row.status = RowStatus::ModelFlag.code();
            } else if f.status == FitStatus::MaxIterations {
                row.status = RowStatus::MaxIterations.code();
            } else if row.status == RowStatus::ZClamped.code()
                || row.status == RowStatus::MaxIterations.code()
            {
                row.status = RowStatus::Converged.code();
            }
        }
        _ => row.status = RowStatus::MleFailed.code(),
    }
}
