//! The Gaussian estimate of one channel ([`SpotFit`]): the elliptical Gaussian with the calibrated
//! orientation fitted by Levenberg–Marquardt on the deconvolved channel (unweighted least squares, thesis
//! Eq. 2.87), with position errors from the least-squares sandwich under the *coloured* noise of deconvolved
//! frames (`Cov = A⁻¹ Jᵀ R J A⁻¹`, `R` = the local noise variance × the Wiener filter's normalised
//! autocorrelation); the stand-in for a failed fit; the width test against the calibration.

use super::{LocalizeScratch, Localizer};
use crate::localize::detect::Candidate;
use crate::localize::fit::FitStatus;

/// One channel's fit of an emitter (px in its region).
#[derive(Debug, Clone, Copy)]
pub(super) struct SpotFit {
    pub(super) x: f64,
    pub(super) y: f64,
    pub(super) sx: f64,
    pub(super) sy: f64,
    pub(super) amp: f64,
    pub(super) bg: f64,
    pub(super) ex: f64,
    pub(super) ey: f64,
    pub(super) chi2: f64,
    pub(super) status: FitStatus,
}

impl SpotFit {
    /// The fitted Gaussian's volume × (1 + `nsr`): the flux (photoelectrons) of the deconvolved spot, before
    /// the profile's intensity scale.
    pub(super) fn flux(&self, nsr: f64) -> f64 {
        self.amp * 2.0 * std::f64::consts::PI * self.sx * self.sy * (1.0 + nsr)
    }
}

impl Localizer {
    /// Fit channel `c` around `pos` (px); Err(status) when the fit gives no position.
    pub(super) fn fit_spot(
        &self,
        c: usize,
        pos: (f64, f64),
        noise_sd: f64,
        s: &mut LocalizeScratch,
    ) -> Result<SpotFit, FitStatus> {
        let win = self.fit_window;
        let img = &s.decon[c];
        let (h, w) = img.dim();
        let half = (win / 2) as i64;
        let c0 = pos.0.floor() as i64 - half;
        let r0 = pos.1.floor() as i64 - half;
        if c0 < 0 || r0 < 0 || c0 + win as i64 > w as i64 || r0 + win as i64 > h as i64 {
            return Err(FitStatus::OutOfWindow);
        }
        s.window.clear();
        for r in 0..win {
            for cc in 0..win {
                s.window.push(img[(r0 as usize + r, c0 as usize + cc)]);
            }
        }
        let (mn, mx) = s
            .window
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let wid = self.profile.widths_px[c]
            .get(self.profile.psf.deconvolution_plane[c])
            .copied()
            .filter(|w| w.0.is_finite() && w.1.is_finite())
            .unwrap_or((1.5, 1.5));
        let init = [
            pos.0 - c0 as f64,
            pos.1 - r0 as f64,
            wid.0,
            wid.1,
            (mx - mn) as f64,
            mn as f64,
        ];
        let r = s.fitters[c].fit(&s.window, win, win, Some(&init));
        match r.status {
            FitStatus::Converged | FitStatus::MaxIterations => {}
            st => return Err(st),
        }
        let p = r.params;
        if !(p[0].is_finite() && p[1].is_finite()) {
            return Err(FitStatus::InvalidInput);
        }
        // Noise of the deconvolved window: the frame's robust level, or (if larger) the local raw variance —
        // background, the emitter's own shot noise and read noise — carried through the Wiener filter.
        let (row, col) = (pos.1.floor() as i64, pos.0.floor() as i64);
        let noise_sd = self.local_noise(&s.chan[c], row, col, noise_sd, &self.noise_kernel[c]);
        let (ex, ey) = self
            .colored_noise_errors(c, &p, win, noise_sd, &mut s.jac)
            .unwrap_or((r.std_errors[0], r.std_errors[1]));
        Ok(SpotFit {
            x: p[0] + c0 as f64,
            y: p[1] + r0 as f64,
            sx: p[2].abs(),
            sy: p[3].abs(),
            amp: p[4],
            bg: p[5],
            ex,
            ey,
            chi2: r.chi2,
            status: r.status,
        })
    }

    /// Position errors (px) of an unweighted least-squares fit on a deconvolved frame whose noise has standard
    /// deviation `noise_sd` and the Wiener filter's correlation: `Cov = A⁻¹ (Jᵀ R J) A⁻¹` with `A = JᵀJ`,
    /// `R = σ²ρ` (sandwich with the coloured noise). `None` if the normal matrix is singular.
    pub(super) fn colored_noise_errors(
        &self,
        c: usize,
        p: &[f64; 6],
        win: usize,
        noise_sd: f64,
        jac: &mut Vec<[f64; 6]>,
    ) -> Option<(f64, f64)> {
        if !(noise_sd.is_finite() && noise_sd > 0.0) {
            return None;
        }
        let (sn, cs) = self.profile.fit_theta_rad[c].sin_cos();
        let n = win * win;
        jac.resize(n, [0.0; 6]);
        for r in 0..win {
            for q in 0..win {
                let (dx, dy) = (q as f64 + 0.5 - p[0], r as f64 + 0.5 - p[1]);
                let u = cs * dx + sn * dy;
                let v = -sn * dx + cs * dy;
                let (sx2, sy2) = (p[2] * p[2], p[3] * p[3]);
                let e = (-0.5 * (u * u / sx2 + v * v / sy2)).exp();
                let ae = p[4] * e;
                jac[r * win + q] = [
                    ae * (u * cs / sx2 - v * sn / sy2),
                    ae * (u * sn / sx2 + v * cs / sy2),
                    ae * u * u / (sx2 * p[2]),
                    ae * v * v / (sy2 * p[3]),
                    e,
                    1.0,
                ];
            }
        }
        let mut a = nalgebra::Matrix6::<f64>::zeros();
        for ji in jac.iter() {
            for m in 0..6 {
                for l in 0..6 {
                    a[(m, l)] += ji[m] * ji[l];
                }
            }
        }
        let ai = a.try_inverse()?;
        // Only the x and y variances are needed: (A⁻¹BA⁻¹)₀₀ = t₀ᵀ R t₀ with t₀ = J·(A⁻¹)₍:,₀₎ (and t₁
        // for y), B = JᵀRJ. Store t₀, t₁ in the first two Jacobian columns (row i of J is not needed
        // again once its t entries are computed).
        for ji in jac.iter_mut() {
            let (mut t0, mut t1) = (0.0, 0.0);
            for m in 0..6 {
                t0 += ji[m] * ai[(m, 0)];
                t1 += ji[m] * ai[(m, 1)];
            }
            ji[0] = t0;
            ji[1] = t1;
        }
        // tᵀRt with R[i, j] = ρ(Δrow, Δcol) (2win−1)² table: for pixel i and row rr of j, the ρ
        // entries of that row are contiguous, starting at column offset win − 1 − qᵢ.
        let rho = &self.noise_corr[c];
        let side = 2 * win - 1;
        let (mut vx, mut vy) = (0.0, 0.0);
        for i in 0..n {
            let (ri, qi) = (i / win, i % win);
            let (mut ux, mut uy) = (0.0, 0.0);
            for rr in 0..win {
                let base = (rr + win - 1 - ri) * side + (win - 1 - qi);
                let rho_row = &rho[base..base + win];
                let jrow = &jac[rr * win..(rr + 1) * win];
                for (w, jj) in rho_row.iter().zip(jrow) {
                    ux += w * jj[0];
                    uy += w * jj[1];
                }
            }
            vx += jac[i][0] * ux;
            vy += jac[i][1] * uy;
        }
        let var = noise_sd * noise_sd;
        let (vx, vy) = (vx * var, vy * var);
        (vx > 0.0 && vy > 0.0).then(|| (vx.sqrt(), vy.sqrt()))
    }

    /// A stand-in for a failed Gaussian fit of channel `c` at detection `d` of an emitter at depth `z_nm`
    /// (calibration frame): the centroid, the calibrated widths at `z_nm`, the peak above background.
    pub(super) fn unfitted(&self, c: usize, d: &Candidate, z_nm: f64) -> SpotFit {
        let zs = &self.profile.z_nm;
        let w = (0..zs.len())
            .min_by(|&a, &b| (zs[a] - z_nm).abs().total_cmp(&(zs[b] - z_nm).abs()))
            .and_then(|k| self.profile.widths_px[c].get(k).copied())
            .filter(|w| w.0.is_finite() && w.1.is_finite() && w.0 > 0.0 && w.1 > 0.0)
            .unwrap_or((1.5, 1.5));
        SpotFit {
            x: d.x_px,
            y: d.y_px,
            sx: w.0,
            sy: w.1,
            amp: f64::from(d.peak - d.background).max(0.0),
            bg: f64::from(d.background),
            ex: f64::NAN,
            ey: f64::NAN,
            chi2: f64::NAN,
            status: FitStatus::Converged,
        }
    }

    /// Widths of both fits within `max_width_ratio` of the calibrated widths at the plane nearest `z`.
    pub(super) fn shape_ok(&self, z_reported: f64, f1: &SpotFit, f2: &SpotFit) -> bool {
        let z = if self.params.z_relative_to_focus {
            z_reported + self.focus_z
        } else {
            z_reported
        };
        let zs = &self.profile.z_nm;
        let Some(k) =
            (0..zs.len()).min_by(|&a, &b| (zs[a] - z).abs().total_cmp(&(zs[b] - z).abs()))
        else {
            return true;
        };
        let r = self.params.max_width_ratio;
        let ok = |got: f64, want: f64| {
            !want.is_finite() || want <= 0.0 || (got / want <= r && want / got <= r)
        };
        let w1 = self.profile.widths_px[0][k];
        let w2 = self.profile.widths_px[1][k];
        ok(f1.sx, w1.0) && ok(f1.sy, w1.1) && ok(f2.sx, w2.0) && ok(f2.sy, w2.1)
    }
}
