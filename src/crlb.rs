//! Cramér–Rao lower bound of 3D localisation (thesis §2.5, Eq. 2.71–2.75).
//!
//! Poisson data model: pixel `k` of channel `c` has expectation `ν = μ + β` with `μ = N_c·PSF_c(x, y, z)` the
//! pixel-integrated signal ([`crate::psf`]) and `β` the background (photons per pixel, per channel). The Fisher
//! matrix of one channel is `I = Σ_k (1/ν_k)·∂ν_k/∂θ·∂ν_k/∂θᵀ` with θ = (x, y, z) and, optionally, the photon
//! count and each channel's background as nuisance parameters. Channels are independent, so their Fisher
//! matrices add; photons are split between channels by their share. The bound on each parameter is
//! `sqrt((I⁻¹)_ii)`; where `I` is singular (e.g. σz of a z-symmetric PSF at focus) the bound is `None`.
//!
//! Derivatives are analytic ([`crate::psf::Deriv`]); a test checks them against central differences.

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::geometry::Rect;
use crate::psf::{effective_defocus_coefficient, Deriv, PsfError, PsfModel, PupilParams};

/// Errors of the CRLB computation.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CrlbError {
    /// A parameter is out of range.
    #[error("{name}: {problem}")]
    Parameter {
        /// Parameter name (as on the command line).
        name: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// The PSF model could not be built.
    #[error(transparent)]
    Psf(#[from] PsfError),
}

/// Which optical configuration to bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CrlbConfig {
    /// The setup's two cubic-mask channels with their focus offsets.
    Biplane,
    /// One cubic-mask channel focused at z = 0 with all photons.
    Single,
    /// Clear aperture (α = 0), one channel focused at z = 0.
    Clear,
    /// Clear aperture plus astigmatism `2π·A·(u² − v²)`, A chosen so that the line foci are `separation_nm` apart.
    Astigmatic {
        /// Distance between the two line foci (nm, object side).
        separation_nm: f64,
    },
    /// Biplane with the aperture decentred by `shift` pupil radii along `angle_rad` in the mask's axes
    /// (default 45°, the diagonal along which the decentre compensates defocus, thesis §2.1).
    BiplaneShiftedAperture {
        /// Decentre (pupil radii).
        shift: f64,
        /// Direction in the mask's axes (rad).
        angle_rad: f64,
    },
}

impl CrlbConfig {
    /// Name used on the command line and in JSON.
    pub fn name(&self) -> &'static str {
        match self {
            CrlbConfig::Biplane => "biplane",
            CrlbConfig::Single => "single",
            CrlbConfig::Clear => "clear",
            CrlbConfig::Astigmatic { .. } => "astigmatic",
            CrlbConfig::BiplaneShiftedAperture { .. } => "biplane-shifted-aperture",
        }
    }
}

/// One imaging channel for the bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelOptics {
    /// Pupil of the channel.
    pub pupil: PupilParams,
    /// Focal plane of the channel relative to the nominal focus (nm, object side): defocus = z − offset.
    pub focus_offset_nm: f64,
    /// Fraction of the emitter's photons detected in this channel.
    pub photon_share: f64,
}

/// Build the channels of a configuration from the instrument's cubic pupil and the two channel focus offsets.
///
/// `base` is the setup's pupil ([`crate::simulate::pupil_from_setup`]); the objective's own aberrations in it
/// (`spherical_waves`, from `optics.spherical_aberration_nm`) are kept in every configuration, including the
/// clear-aperture and astigmatic comparisons, which only change the mask.
pub fn channels_for(
    config: CrlbConfig,
    base: &PupilParams,
    offsets_nm: [f64; 2],
) -> Vec<ChannelOptics> {
    let two = |pupil: PupilParams| {
        offsets_nm
            .iter()
            .map(|&o| ChannelOptics {
                pupil,
                focus_offset_nm: o,
                photon_share: 0.5,
            })
            .collect()
    };
    let one = |pupil: PupilParams| {
        vec![ChannelOptics {
            pupil,
            focus_offset_nm: 0.0,
            photon_share: 1.0,
        }]
    };
    let mut clear = *base;
    clear.cubic_alpha_waves = 0.0;
    match config {
        CrlbConfig::Biplane => two(*base),
        CrlbConfig::Single => one(*base),
        CrlbConfig::Clear => one(clear),
        CrlbConfig::Astigmatic { separation_nm } => {
            let c = effective_defocus_coefficient(
                base.numerical_aperture,
                base.immersion_index,
                base.wavelength_nm,
            );
            clear.astigmatism_waves = 0.5 * c.abs() * separation_nm;
            one(clear)
        }
        CrlbConfig::BiplaneShiftedAperture { shift, angle_rad } => {
            let mut p = *base;
            let a = angle_rad + base.cubic_angle_rad;
            p.aperture_shift = (shift * a.cos(), shift * a.sin());
            two(p)
        }
    }
}

/// Conditions of the bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrlbParams {
    /// Pixel size (nm, object side).
    pub pixel_nm: f64,
    /// Signal photons per emitter, total over channels.
    pub photons: f64,
    /// Background photons per pixel, per channel.
    pub background: f64,
    /// First depth (nm).
    pub z_min_nm: f64,
    /// Last depth (nm), inclusive when on the step grid.
    pub z_max_nm: f64,
    /// Depth step (nm).
    pub z_step_nm: f64,
    /// Square window side (px); `None` = the PSF model's domain, which contains the PSF over the whole range.
    pub roi_px: Option<usize>,
    /// Treat photons and per-channel backgrounds as unknown nuisance parameters.
    pub nuisance: bool,
}

/// The bound per depth and its means over the range (nm).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CrlbReport {
    /// Configuration name.
    pub config: String,
    /// Depths (nm).
    pub z_nm: Vec<f64>,
    /// σx per depth (nm), `None` where the Fisher matrix is singular.
    pub sigma_x_nm: Vec<Option<f64>>,
    /// σy per depth (nm).
    pub sigma_y_nm: Vec<Option<f64>>,
    /// σz per depth (nm).
    pub sigma_z_nm: Vec<Option<f64>>,
    /// Means over the depths where the bound exists.
    pub mean: CrlbMean,
    /// Window side used (px).
    pub roi_px: usize,
}

/// Mean bounds over a depth range (nm); `None` if no depth had a finite bound.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CrlbMean {
    /// Mean σx (nm).
    pub sigma_x_nm: Option<f64>,
    /// Mean σy (nm).
    pub sigma_y_nm: Option<f64>,
    /// Mean σz (nm).
    pub sigma_z_nm: Option<f64>,
}

/// Fisher information of Poisson pixels: `Σ_k ∂ν_k ∂ν_kᵀ / ν_k` for expectations `nu` and derivative images
/// `dnu[j]` (same length as `nu`). Pixels with `ν ≤ 0` carry no information and are skipped.
pub fn fisher_poisson(nu: &[f64], dnu: &[&[f64]]) -> DMatrix<f64> {
    let p = dnu.len();
    let mut m = DMatrix::zeros(p, p);
    for k in 0..nu.len() {
        let v = nu[k];
        if v <= 0.0 || !v.is_finite() {
            continue;
        }
        for i in 0..p {
            let di = dnu[i][k] / v;
            if di == 0.0 {
                continue;
            }
            for j in i..p {
                m[(i, j)] += di * dnu[j][k];
            }
        }
    }
    for i in 0..p {
        for j in 0..i {
            m[(i, j)] = m[(j, i)];
        }
    }
    m
}

/// Square roots of the diagonal of `I⁻¹`, `None` for parameters that are not identifiable (singular or
/// ill-conditioned Fisher matrix: relative eigenvalue below 1e-10 along a direction involving the parameter).
pub fn bounds_from_fisher(fisher: &DMatrix<f64>) -> Vec<Option<f64>> {
    let p = fisher.nrows();
    // Scale to unit diagonal for conditioning.
    let d: Vec<f64> = (0..p).map(|i| fisher[(i, i)].max(0.0).sqrt()).collect();
    let dmax = d
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    // A parameter whose information is zero up to rounding (e.g. ∂ν/∂z of a z-symmetric PSF at focus, which
    // is ~1e-16 of the lateral one) is not identifiable; it decouples, so the others are bounded by the
    // sub-matrix without it.
    let informative: Vec<usize> = (0..p)
        .filter(|&i| d[i].is_finite() && d[i] > 1e-9 * dmax)
        .collect();
    if informative.len() < p {
        let mut out = vec![None; p];
        if informative.is_empty() {
            return out;
        }
        let sub = DMatrix::from_fn(informative.len(), informative.len(), |a, b| {
            fisher[(informative[a], informative[b])]
        });
        for (a, v) in bounds_from_fisher(&sub).into_iter().enumerate() {
            out[informative[a]] = v;
        }
        return out;
    }
    let scaled = DMatrix::from_fn(p, p, |i, j| fisher[(i, j)] / (d[i] * d[j]));
    let eig = scaled.clone().symmetric_eigen();
    let mut out = vec![None; p];
    // Invert via the eigen-decomposition, flagging directions with tiny eigenvalues.
    let tiny = 1e-10;
    for i in 0..p {
        let mut var = 0.0;
        let mut singular = false;
        for k in 0..p {
            let lam = eig.eigenvalues[k];
            let vik = eig.eigenvectors[(i, k)];
            if lam <= tiny {
                if vik.abs() > 1e-6 {
                    singular = true;
                }
                continue;
            }
            var += vik * vik / lam;
        }
        if !singular && var.is_finite() && var > 0.0 {
            out[i] = Some(var.sqrt() / d[i]);
        }
    }
    out
}

/// Bound (σx, σy, σz in nm) of one emitter at depth `z_nm` seen by `channels`, with models planned beforehand.
fn bound_at(
    models: &[PsfModel],
    channels: &[ChannelOptics],
    params: &CrlbParams,
    roi: usize,
    z_nm: f64,
) -> [Option<f64>; 3] {
    let nch = channels.len();
    let npar = if params.nuisance { 4 + nch } else { 3 };
    let mut fisher = DMatrix::zeros(npar, npar);
    let npx = roi * roi;
    let mut val = vec![0.0; npx];
    let mut dx = vec![0.0; npx];
    let mut dy = vec![0.0; npx];
    let mut dz = vec![0.0; npx];
    let ones = vec![1.0; npx];
    let zeros = vec![0.0; npx];
    for (c, (model, ch)) in models.iter().zip(channels).enumerate() {
        let mut s = model.scratch();
        let d = z_nm - ch.focus_offset_nm;
        let spec = model.spectrum(d, true, &mut s);
        // Emitter at a pixel centre near the middle of the window; window centred on the PSF's box.
        let p = params.pixel_nm;
        let (cx, cy) = model.centre_offset_nm();
        let half = (roi / 2) as f64;
        let base = 4.0 * roi as f64;
        let xe = (base + 0.5) * p;
        let ye = (base + 0.5) * p;
        let x0 = ((xe + cx) / p - half).floor().max(0.0) as usize;
        let y0 = ((ye + cy) / p - half).floor().max(0.0) as usize;
        let rect = Rect {
            x: x0,
            y: y0,
            width: roi,
            height: roi,
        };
        let n_c = params.photons * ch.photon_share;
        // The PSF calls cannot fail: buffers have the window's size.
        let _ = model.render_roi(&spec, xe, ye, &rect, Deriv::Value, &mut s, &mut val);
        let _ = model.render_roi(&spec, xe, ye, &rect, Deriv::X, &mut s, &mut dx);
        let _ = model.render_roi(&spec, xe, ye, &rect, Deriv::Y, &mut s, &mut dy);
        let _ = model.render_roi(&spec, xe, ye, &rect, Deriv::Z, &mut s, &mut dz);
        let nu: Vec<f64> = val.iter().map(|v| n_c * v + params.background).collect();
        for v in dx.iter_mut().chain(dy.iter_mut()).chain(dz.iter_mut()) {
            *v *= n_c;
        }
        let f = if params.nuisance {
            // ∂ν/∂N = share·PSF; ∂ν/∂b_c = 1 for this channel, 0 for the others.
            let dn: Vec<f64> = val.iter().map(|v| ch.photon_share * v).collect();
            let mut cols: Vec<&[f64]> = vec![&dx, &dy, &dz, &dn];
            for j in 0..nch {
                cols.push(if j == c { &ones } else { &zeros });
            }
            fisher_poisson(&nu, &cols)
        } else {
            fisher_poisson(&nu, &[&dx, &dy, &dz])
        };
        fisher += f;
    }
    let b = bounds_from_fisher(&fisher);
    [b[0], b[1], b[2]]
}

/// Compute the bound over the depth range for the given channels.
///
/// # Errors
/// Invalid parameters (non-finite, step ≤ 0, photons ≤ 0, background < 0, empty range) or PSF planning errors.
pub fn compute(
    config_name: &str,
    channels: &[ChannelOptics],
    params: &CrlbParams,
) -> Result<CrlbReport, CrlbError> {
    let bad = |name, problem: String| Err(CrlbError::Parameter { name, problem });
    if !(params.photons.is_finite() && params.photons > 0.0) {
        return bad("--photons", format!("must be > 0, got {}", params.photons));
    }
    if !(params.background.is_finite() && params.background >= 0.0) {
        return bad(
            "--background",
            format!("must be ≥ 0, got {}", params.background),
        );
    }
    if !(params.z_step_nm.is_finite() && params.z_step_nm > 0.0) {
        return bad(
            "--z-step-nm",
            format!("must be > 0, got {}", params.z_step_nm),
        );
    }
    if !(params.z_min_nm.is_finite()
        && params.z_max_nm.is_finite()
        && params.z_min_nm <= params.z_max_nm)
    {
        return bad(
            "--z-min-nm/--z-max-nm",
            format!(
                "need finite min ≤ max, got {} … {}",
                params.z_min_nm, params.z_max_nm
            ),
        );
    }
    if params.background == 0.0 {
        // Zero background is allowed, but pixels with ν = 0 carry no information (skipped).
    }
    let count =
        ((params.z_max_nm - params.z_min_nm) / params.z_step_nm + 1e-9).floor() as usize + 1;
    if count > 100_000 {
        return bad("--z-step-nm", format!("{count} depths is too many"));
    }
    if channels.is_empty() {
        return bad("--config", "no channels".into());
    }
    let zs: Vec<f64> = (0..count)
        .map(|i| params.z_min_nm + i as f64 * params.z_step_nm)
        .collect();
    let min_dom = params.roi_px.unwrap_or(0);
    let models = channels
        .iter()
        .map(|ch| {
            PsfModel::new(
                &ch.pupil,
                params.pixel_nm,
                params.z_min_nm - ch.focus_offset_nm,
                params.z_max_nm - ch.focus_offset_nm,
                min_dom,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let roi = params
        .roi_px
        .unwrap_or_else(|| models.iter().map(|m| m.domain_px()).max().unwrap_or(64));
    if roi == 0 {
        return bad("--roi-px", "must be > 0".into());
    }
    let rows: Vec<[Option<f64>; 3]> = zs
        .par_iter()
        .map(|&z| bound_at(&models, channels, params, roi, z))
        .collect();
    let col = |i: usize| rows.iter().map(|r| r[i]).collect::<Vec<_>>();
    let mean = |v: &[Option<f64>]| {
        let f: Vec<f64> = v.iter().flatten().copied().collect();
        if f.is_empty() {
            None
        } else {
            Some(f.iter().sum::<f64>() / f.len() as f64)
        }
    };
    let (sx, sy, sz) = (col(0), col(1), col(2));
    Ok(CrlbReport {
        config: config_name.to_string(),
        mean: CrlbMean {
            sigma_x_nm: mean(&sx),
            sigma_y_nm: mean(&sy),
            sigma_z_nm: mean(&sz),
        },
        z_nm: zs,
        sigma_x_nm: sx,
        sigma_y_nm: sy,
        sigma_z_nm: sz,
        roi_px: roi,
    })
}

impl CrlbReport {
    /// Human-readable table.
    pub fn to_text(&self) -> String {
        let f = |v: Option<f64>| v.map_or("       –".to_string(), |x| format!("{x:8.2}"));
        let mut s = format!(
            "CRLB, config {} (window {} px)\n    z [nm]   σx [nm]  σy [nm]  σz [nm]\n",
            self.config, self.roi_px
        );
        for i in 0..self.z_nm.len() {
            s += &format!(
                "{:10.1} {} {} {}\n",
                self.z_nm[i],
                f(self.sigma_x_nm[i]),
                f(self.sigma_y_nm[i]),
                f(self.sigma_z_nm[i])
            );
        }
        s += &format!(
            "      mean {} {} {}\n",
            f(self.mean.sigma_x_nm),
            f(self.mean.sigma_y_nm),
            f(self.mean.sigma_z_nm)
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn erf(x: f64) -> f64 {
        libm::erf(x)
    }

    /// Mortensen et al. 2010 Poisson (no EM excess) information limit for a pixelated 2D Gaussian with uniform
    /// background: var = σa²/N · [1 + ∫₀¹ ln t / (1 + t/τ) dt]⁻¹, σa² = σ² + a²/12, τ = 2πσa²b/(N a²).
    fn mortensen_var(sigma: f64, a: f64, n: f64, b: f64) -> f64 {
        let sa2 = sigma * sigma + a * a / 12.0;
        let tau = 2.0 * std::f64::consts::PI * sa2 * b / (n * a * a);
        let k = 200_000;
        let mut integral = 0.0;
        for i in 0..k {
            let t = (i as f64 + 0.5) / k as f64;
            integral += t.ln() / (1.0 + t / tau) / k as f64;
        }
        sa2 / n / (1.0 + integral)
    }

    #[test]
    fn gaussian_spot_bound_matches_mortensen() {
        // Pixel-integrated Gaussian (erf), exact derivatives, large window.
        let (sigma, a, n, b) = (130.0, 100.0, 2000.0, 5.0);
        let w = 41usize;
        let (xe, ye) = (20.3 * a, 20.6 * a);
        let mut nu = vec![0.0; w * w];
        let mut dx = vec![0.0; w * w];
        let mut dy = vec![0.0; w * w];
        let s2 = std::f64::consts::SQRT_2 * sigma;
        let g = |x: f64| {
            (-(x * x) / (2.0 * sigma * sigma)).exp() / ((2.0 * std::f64::consts::PI).sqrt() * sigma)
        };
        for r in 0..w {
            for c in 0..w {
                let (x0, x1) = (c as f64 * a - xe, (c + 1) as f64 * a - xe);
                let (y0, y1) = (r as f64 * a - ye, (r + 1) as f64 * a - ye);
                let ex = 0.5 * (erf(x1 / s2) - erf(x0 / s2));
                let ey = 0.5 * (erf(y1 / s2) - erf(y0 / s2));
                nu[r * w + c] = n * ex * ey + b;
                // d/dxe of ∫_{x0}^{x1} g = g(x0) − g(x1) (x shifts with −xe).
                dx[r * w + c] = n * (g(x0) - g(x1)) * ey;
                dy[r * w + c] = n * ex * (g(y0) - g(y1));
            }
        }
        let f = fisher_poisson(&nu, &[&dx, &dy]);
        let bnd = bounds_from_fisher(&f);
        let expect = mortensen_var(sigma, a, n, b).sqrt();
        for v in bnd {
            let v = v.unwrap();
            assert!(
                (v / expect - 1.0).abs() < 0.05,
                "bound {v} vs Mortensen {expect}"
            );
        }
    }

    #[test]
    fn singular_fisher_gives_none() {
        let f = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0]);
        assert_eq!(bounds_from_fisher(&f), vec![None, None]);
        let f = DMatrix::from_row_slice(2, 2, &[4.0, 0.0, 0.0, 0.0]);
        let b = bounds_from_fisher(&f);
        assert!(b[1].is_none());
    }

    #[test]
    fn clear_aperture_sigma_z_singular_at_focus() {
        let base = PupilParams::cubic(0.5, 1.0, 530.0, 3.0, 0.0);
        let ch = channels_for(CrlbConfig::Clear, &base, [0.0, 0.0]);
        let params = CrlbParams {
            pixel_nm: 162.5,
            photons: 4000.0,
            background: 5.0,
            z_min_nm: -1000.0,
            z_max_nm: 1000.0,
            z_step_nm: 1000.0,
            roi_px: None,
            nuisance: false,
        };
        let r = compute("clear", &ch, &params).unwrap();
        assert!(r.sigma_z_nm[1].is_none(), "{:?}", r.sigma_z_nm);
        assert!(r.sigma_z_nm[0].is_some() && r.sigma_x_nm[1].is_some());
        // Symmetric about focus.
        let (a, b) = (r.sigma_z_nm[0].unwrap(), r.sigma_z_nm[2].unwrap());
        assert!((a / b - 1.0).abs() < 1e-6);
    }
}
