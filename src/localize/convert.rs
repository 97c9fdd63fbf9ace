//! From the two channels' Gaussian estimates to a table row: the signed disparity `u·(p₂ − F(p₁))` → z
//! through the per-section tables; x, y from each channel with the cubic translation removed (lateral
//! tables, referred to the reference channel at its turning point), combined with the variance-minimising
//! weight; the fits' position errors propagated through the whole chain with a numerical Jacobian (so the
//! uncertainties include the coupling between the z error and the lateral correction; thesis Eq. 4.14 is the
//! z part); intensity in photons (each channel's fitted volume over the profile's intensity scale at the
//! row's depth).

use super::spots::SpotFit;
use super::{LateralMode, Localizer};
use crate::io::table::{Localization, RowStatus};
use crate::profile::ztable::ZLookup;

impl Localizer {
    /// Disparity (nm), z lookup and the two channels' corrected reference positions (px) for measured positions.
    pub(super) fn chain(
        &self,
        p1: (f64, f64),
        p2: (f64, f64),
    ) -> (f64, ZLookup, (f64, f64), (f64, f64), bool) {
        let pix = self.pixel_nm;
        let m = self.map.apply(p1.0, p1.1);
        let d = ((p2.0 - m.x) * self.u.0 + (p2.1 - m.y) * self.u.1) * pix;
        let zl = self
            .profile
            .sections
            .z_of(&self.profile.z_table, p1.0 * pix, p1.1 * pix, d);
        let z = zl.z_nm;
        let l1 = &self.profile.lateral[0];
        let l2 = &self.profile.lateral[1];
        let s1 = l1.shift_px(z);
        let a = (p1.0 - s1.0, p1.1 - s1.1);
        // Channel 2 → its position at the focus plane → channel 1 at the focus plane → turning point.
        let zf = self.profile.z_nm[self.profile.maps.focus_plane];
        let s2 = l2.shift_px(z);
        let s2f = l2.shift_px(zf);
        let q = (p2.0 - s2.0 + s2f.0, p2.1 - s2.1 + s2f.1);
        let back = self
            .map
            .inverse_apply(q.0, q.1)
            .map(|mp| (mp.x, mp.y))
            .unwrap_or_else(|| self.map_inv_affine.apply(q.0, q.1));
        let s1f = l1.shift_px(zf);
        let b = (back.0 - s1f.0, back.1 - s1f.1);
        (d, zl, a, b, m.inside)
    }

    /// Build the localisation row with propagated uncertainties.
    pub(super) fn assemble(
        &self,
        frame: u32,
        f1: &SpotFit,
        f2: &SpotFit,
        bkgstd: f64,
    ) -> Localization {
        let pix = self.pixel_nm;
        let (d, zl, a, b, inside) = self.chain((f1.x, f1.y), (f2.x, f2.y));
        // Input errors (px): least-squares errors under the deconvolved frames' coloured noise.
        let sig = [f1.ex, f1.ey, f2.ex, f2.ey];
        let sig: Vec<f64> = sig
            .iter()
            .map(|v| if v.is_finite() && *v > 0.0 { *v } else { 0.05 })
            .collect();
        // Numerical Jacobian of (z, ax, ay, bx, by) with respect to (p1x, p1y, p2x, p2y).
        let base = [f1.x, f1.y, f2.x, f2.y];
        let mut jac = [[0.0f64; 4]; 5];
        for i in 0..4 {
            let h = (0.05 * sig[i]).max(1e-4);
            let mut pp = base;
            let mut pm = base;
            pp[i] += h;
            pm[i] -= h;
            let (_, zp, ap, bp, _) = self.chain((pp[0], pp[1]), (pp[2], pp[3]));
            let (_, zm, am, bm, _) = self.chain((pm[0], pm[1]), (pm[2], pm[3]));
            let vp = [zp.z_nm, ap.0, ap.1, bp.0, bp.1];
            let vm = [zm.z_nm, am.0, am.1, bm.0, bm.1];
            for o in 0..5 {
                jac[o][i] = (vp[o] - vm[o]) / (2.0 * h);
            }
        }
        // Covariance of the outputs (inputs independent).
        let cov = |o1: usize, o2: usize| -> f64 {
            (0..4)
                .map(|i| jac[o1][i] * jac[o2][i] * sig[i] * sig[i])
                .sum()
        };
        let combine = |ia: usize, ib: usize, va: f64, vb: f64| -> (f64, f64) {
            let (vaa, vbb, vab) = (cov(ia, ia), cov(ib, ib), cov(ia, ib));
            let w = match self.params.lateral {
                LateralMode::Reference => 1.0,
                LateralMode::Average => 0.5,
                LateralMode::Weighted => {
                    let den = vaa + vbb - 2.0 * vab;
                    if den > 0.0 {
                        ((vbb - vab) / den).clamp(0.0, 1.0)
                    } else {
                        0.5
                    }
                }
            };
            let var = w * w * vaa + (1.0 - w) * (1.0 - w) * vbb + 2.0 * w * (1.0 - w) * vab;
            (w * va + (1.0 - w) * vb, var.max(0.0).sqrt())
        };
        let (x_px, sx_px) = combine(1, 3, a.0, b.0);
        let (y_px, sy_px) = combine(2, 4, a.1, b.1);
        let sz = cov(0, 0).max(0.0).sqrt();
        let z = if self.params.z_relative_to_focus {
            zl.z_nm - self.focus_z
        } else {
            zl.z_nm
        };
        let nsr = self.profile.psf.nsr;
        let status = if zl.clamped {
            RowStatus::ZClamped.code()
        } else if !inside {
            RowStatus::OutsideMap.code()
        } else {
            // The worse of the two fits (both converged or at their iteration limit: the codes are equal).
            f1.status.code().max(f2.status.code())
        };
        let (ux, uy) = (sx_px * pix, sy_px * pix);
        let off = self
            .profile
            .summary
            .model_lateral_offset_nm
            .unwrap_or([0.0; 2]);
        Localization {
            frame,
            x_nm: x_px * pix - off[0],
            y_nm: y_px * pix - off[1],
            z_nm: z,
            sigma1_nm: f1.sx * pix,
            sigma2_nm: f1.sy * pix,
            intensity: f1.flux(nsr) / self.intensity_scale.at(0, zl.z_nm)
                + f2.flux(nsr) / self.intensity_scale.at(1, zl.z_nm),
            offset: 0.5 * (f1.bg + f2.bg),
            bkgstd,
            chi2: f1.chi2 + f2.chi2,
            uncertainty_xy_nm: (0.5 * (ux * ux + uy * uy)).sqrt(),
            uncertainty_z_nm: sz,
            uncertainty_x_nm: ux,
            uncertainty_y_nm: uy,
            disparity_nm: d,
            status,
        }
    }
}
