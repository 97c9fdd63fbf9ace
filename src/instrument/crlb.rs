//! Cramér–Rao lower bound of 3D localisation (thesis §2.5, Eq. 2.71–2.75).
//!
//! Data model: pixel `k` of channel `c` has expectation `ν = μ + β` with `μ = N_c·PSF_c(x, y, z)` the
//! pixel-integrated signal ([`crate::instrument::psf`]) and `β` the background (photons per pixel, per channel),
//! read with the camera's noise ([`PixelNoise`]: shot noise, read noise σ_r, ADU rounding q²/12, EM excess F²).
//! The Fisher matrix of one channel is `I = Σ_k ∂ν_k/∂θ·∂ν_k/∂θᵀ / (F²·ν_k + σ_r² + q²/12)` (the
//! shifted-Poisson approximation of Smith et al. 2010 / Huang et al. 2013; [`PixelNoise::POISSON`] gives the
//! Poisson information `Σ_k (1/ν_k)·∂ν_k ∂ν_kᵀ` exactly) with θ = (x, y, z) and, optionally, the photon
//! count and each channel's background as nuisance parameters. Channels are independent, so their Fisher
//! matrices add; photons are split between channels by their share. The bound on each parameter is
//! `sqrt((I⁻¹)_ii)`; where `I` is singular (e.g. σz of a z-symmetric PSF at focus) the bound is `None`.
//!
//! Derivatives are analytic ([`crate::instrument::psf::Deriv`]); a test checks them against central differences.
//!
//! Window: by default the PSF model's whole periodic domain, which contains the PSF over the whole depth range
//! (the infinite-plane bound). With [`CrlbParams::roi_px`] `= Some(w)` the sum runs over a `w × w` window
//! centred, at each depth and in each channel, on the brightest pixel of the emitter's image — the main lobe,
//! where the Gaussian fit of the calibration and the lateral tables put the image centre, and hence where the
//! spline MLE centres its fit windows (`mle::JointFitter::window_corner`). This is the like-for-like bound of
//! a `w × w` spline-MLE fit (with `nuisance` for its fitted photons and backgrounds).

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::instrument::psf::{
    effective_defocus_coefficient, Deriv, PsfError, PsfModel, PsfScratch, PsfSpectrum, PupilParams,
};
use crate::util::geometry::Rect;

mod noise;
pub use noise::{fisher_information, PixelNoise};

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

/// Largest window side accepted by [`compute`] (px); larger windows only add pixels outside the PSF's domain.
pub const MAX_ROI_PX: usize = 1024;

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
/// `base` is the setup's pupil ([`crate::instrument::simulate::pupil_from_setup`]); the objective's own aberrations in it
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
    /// Square window side (px, at most [`MAX_ROI_PX`]) centred on the brightest pixel of the emitter's image
    /// at each depth, as the spline MLE centres its fit windows; `None` = the PSF model's whole domain, which
    /// contains the PSF over the whole range (the infinite-plane bound).
    pub roi_px: Option<usize>,
    /// Treat photons and per-channel backgrounds as unknown nuisance parameters.
    pub nuisance: bool,
    /// Camera noise on top of the shot noise ([`PixelNoise::from_camera`] for a setup's camera,
    /// [`PixelNoise::POISSON`] for the shot-noise-only bound).
    pub noise: PixelNoise,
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
    /// Pixel noise model of the bound.
    pub noise: PixelNoise,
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

/// Fisher information of Poisson pixels: `Σ_k ∂ν_k ∂ν_kᵀ / ν_k` for expectations `nu` (e⁻) and derivative
/// images `dnu[j]` (same length as `nu`); [`fisher_information`] with [`PixelNoise::POISSON`]. Pixels with
/// `ν ≤ 0` carry no information and are skipped.
pub fn fisher_poisson(nu: &[f64], dnu: &[&[f64]]) -> DMatrix<f64> {
    fisher_information(nu, dnu, &PixelNoise::POISSON)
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

/// Where the window of [`bound_at`] sits: the model's whole domain, or a `side × side` window centred on the
/// brightest pixel of the emitter's image at its depth.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Window {
    /// A window of the given side (the largest channel domain) centred on the channel's periodic domain,
    /// which contains the PSF over the whole range (the infinite-plane bound).
    Domain(usize),
    /// Centred on the image's brightest pixel (the main lobe, where the Gaussian fit and hence the spline MLE
    /// centre their windows: `mle::JointFitter::window_corner`).
    OnImage(usize),
}

/// Window of channel pixels for an emitter whose image over the model's domain (first pixel `origin`,
/// `n × n` row-major) is `image` (unused for [`Window::Domain`]).
fn place_window(window: Window, origin: (i64, i64), n: usize, image: &[f64]) -> Rect {
    let (x0, y0, side) = match window {
        // Centred on this channel's domain; `side` may exceed `n` (the other channel's domain is larger).
        Window::Domain(side) => {
            let lo = (side as i64 - n as i64) / 2;
            (origin.0 - lo, origin.1 - lo, side)
        }
        Window::OnImage(side) => {
            // First brightest pixel in row-major order (deterministic on ties).
            let mut best = (0usize, f64::NEG_INFINITY);
            for (i, &v) in image.iter().enumerate() {
                if v > best.1 {
                    best = (i, v);
                }
            }
            let (col, row) = ((best.0 % n) as i64, (best.0 / n) as i64);
            let half = (side / 2) as i64;
            (origin.0 + col - half, origin.1 + row - half, side)
        }
    };
    // The emitter is placed far enough from the channel origin (see `bound_at`) that these are ≥ 0.
    Rect {
        x: x0.max(0) as usize,
        y: y0.max(0) as usize,
        width: side,
        height: side,
    }
}

/// Fisher information of one channel of a [`bound_at`] sum: `spec` is the channel's PSF spectrum (with its z
/// derivative) at the emitter's defocus from the channel's focal plane, and the emitter sends `photons_c` photons into it, over `background` e⁻/px. `dom_px` is the largest channel
/// domain of the sum (it places the emitter and sizes a [`Window::Domain`]). Parameters: (x, y, z) per nm
/// (3 × 3), or with `nuisance = Some((share, channel, nch))` (x, y, z, N, b₁ … b_nch) where ∂ν/∂N = share·PSF and
/// only this channel's background column is non-zero.
#[allow(clippy::too_many_arguments)]
pub(crate) fn channel_fisher(
    model: &PsfModel,
    spec: &PsfSpectrum,
    photons_c: f64,
    background: f64,
    noise: &PixelNoise,
    window: Window,
    dom_px: usize,
    nuisance: Option<(f64, usize, usize)>,
    s: &mut PsfScratch,
) -> DMatrix<f64> {
    let roi = match window {
        Window::Domain(side) | Window::OnImage(side) => side,
    };
    let npx = roi * roi;
    let mut val = vec![0.0; npx];
    let mut dx = vec![0.0; npx];
    let mut dy = vec![0.0; npx];
    let mut dz = vec![0.0; npx];
    // Emitter at a pixel centre, far enough from the channel origin that every window lies at x, y ≥ 0.
    let p = model.pixel_nm();
    let base = 4.0 * (roi.max(dom_px)) as f64;
    let xe = (base + 0.5) * p;
    let ye = (base + 0.5) * p;
    let n = model.domain_px();
    let origin = model.domain_origin(xe, ye);
    let rect = match window {
        Window::Domain(_) => place_window(window, origin, n, &[]),
        Window::OnImage(_) => {
            let whole = Rect {
                x: origin.0.max(0) as usize,
                y: origin.1.max(0) as usize,
                width: n,
                height: n,
            };
            let mut image = vec![0.0; n * n];
            let _ = model.render_roi(spec, xe, ye, &whole, Deriv::Value, s, &mut image);
            place_window(window, origin, n, &image)
        }
    };
    // The PSF calls cannot fail: buffers have the window's size. Two quantities per FFT.
    let pair = [Deriv::Value, Deriv::Z];
    let _ = model.render_roi_pair(spec, xe, ye, &rect, pair, s, &mut val, &mut dz);
    let pair = [Deriv::X, Deriv::Y];
    let _ = model.render_roi_pair(spec, xe, ye, &rect, pair, s, &mut dx, &mut dy);
    let nu: Vec<f64> = val.iter().map(|v| photons_c * v + background).collect();
    for v in dx.iter_mut().chain(dy.iter_mut()).chain(dz.iter_mut()) {
        *v *= photons_c;
    }
    match nuisance {
        Some((share, c, nch)) => {
            // ∂ν/∂N = share·PSF; ∂ν/∂b_c = 1 for this channel, 0 for the others.
            let ones = vec![1.0; npx];
            let zeros = vec![0.0; npx];
            let dn: Vec<f64> = val.iter().map(|v| share * v).collect();
            let mut cols: Vec<&[f64]> = vec![&dx, &dy, &dz, &dn];
            for j in 0..nch {
                cols.push(if j == c { &ones } else { &zeros });
            }
            fisher_information(&nu, &cols, noise)
        }
        None => fisher_information(&nu, &[&dx, &dy, &dz], noise),
    }
}

/// Bound (σx, σy, σz in nm) of one emitter at depth `z_nm` seen by `channels`, with models planned beforehand.
fn bound_at(
    models: &[PsfModel],
    channels: &[ChannelOptics],
    params: &CrlbParams,
    window: Window,
    z_nm: f64,
) -> [Option<f64>; 3] {
    let nch = channels.len();
    let npar = if params.nuisance { 4 + nch } else { 3 };
    let mut fisher = DMatrix::zeros(npar, npar);
    let dom = models.iter().map(|m| m.domain_px()).max().unwrap_or(1);
    for (c, (model, ch)) in models.iter().zip(channels).enumerate() {
        let mut s = model.scratch();
        let nuisance = params.nuisance.then_some((ch.photon_share, c, nch));
        let spec = model.spectrum(z_nm - ch.focus_offset_nm, true, &mut s);
        fisher += channel_fisher(
            model,
            &spec,
            params.photons * ch.photon_share,
            params.background,
            &params.noise,
            window,
            dom,
            nuisance,
            &mut s,
        );
    }
    let b = bounds_from_fisher(&fisher);
    [b[0], b[1], b[2]]
}

/// The depths of `params`' range (nm), after checking every condition of the bound.
///
/// # Errors
/// Non-finite values, step ≤ 0, photons ≤ 0, background < 0, min > max, invalid noise, > 100,000 depths.
pub(crate) fn depths(params: &CrlbParams) -> Result<Vec<f64>, CrlbError> {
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
    if let Err(problem) = params.noise.validate() {
        return bad("camera noise", problem);
    }
    let count =
        ((params.z_max_nm - params.z_min_nm) / params.z_step_nm + 1e-9).floor() as usize + 1;
    if count > 100_000 {
        return bad("--z-step-nm", format!("{count} depths is too many"));
    }
    Ok((0..count)
        .map(|i| params.z_min_nm + i as f64 * params.z_step_nm)
        .collect())
}

/// The window of a bound: `roi_px` (validated against [`MAX_ROI_PX`]) or, for `None`, the whole domain of
/// `dom_px`; with its side (px).
///
/// # Errors
/// A window side of 0 or above [`MAX_ROI_PX`].
pub(crate) fn window_for(
    roi_px: Option<usize>,
    dom_px: usize,
) -> Result<(Window, usize), CrlbError> {
    let bad = |problem: String| {
        Err(CrlbError::Parameter {
            name: "--roi-px",
            problem,
        })
    };
    match roi_px {
        None => Ok((Window::Domain(dom_px), dom_px)),
        Some(0) => bad("must be > 0".into()),
        Some(side) if side > MAX_ROI_PX => bad(format!("must be ≤ {MAX_ROI_PX}, got {side}")),
        Some(side) => Ok((Window::OnImage(side), side)),
    }
}

/// Mean of the values that exist (the depths where the bound is finite); `None` if there are none.
pub fn mean_defined(v: &[Option<f64>]) -> Option<f64> {
    let f: Vec<f64> = v.iter().flatten().copied().collect();
    if f.is_empty() {
        None
    } else {
        Some(f.iter().sum::<f64>() / f.len() as f64)
    }
}

/// Compute the bound over the depth range for the given channels.
///
/// # Errors
/// Invalid parameters (non-finite, step ≤ 0, photons ≤ 0, background < 0, empty range, invalid noise) or PSF
/// planning errors.
pub fn compute(
    config_name: &str,
    channels: &[ChannelOptics],
    params: &CrlbParams,
) -> Result<CrlbReport, CrlbError> {
    let zs = depths(params)?;
    if channels.is_empty() {
        return Err(CrlbError::Parameter {
            name: "--config",
            problem: "no channels".into(),
        });
    }
    let models = channels
        .iter()
        .map(|ch| {
            PsfModel::new(
                &ch.pupil,
                params.pixel_nm,
                params.z_min_nm - ch.focus_offset_nm,
                params.z_max_nm - ch.focus_offset_nm,
                0,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let dom = models.iter().map(|m| m.domain_px()).max().unwrap_or(64);
    let (window, roi) = window_for(params.roi_px, dom)?;
    let rows: Vec<[Option<f64>; 3]> = zs
        .par_iter()
        .map(|&z| bound_at(&models, channels, params, window, z))
        .collect();
    let col = |i: usize| rows.iter().map(|r| r[i]).collect::<Vec<_>>();
    let (sx, sy, sz) = (col(0), col(1), col(2));
    Ok(CrlbReport {
        config: config_name.to_string(),
        mean: CrlbMean {
            sigma_x_nm: mean_defined(&sx),
            sigma_y_nm: mean_defined(&sy),
            sigma_z_nm: mean_defined(&sz),
        },
        z_nm: zs,
        sigma_x_nm: sx,
        sigma_y_nm: sy,
        sigma_z_nm: sz,
        roi_px: roi,
        noise: params.noise,
    })
}

impl CrlbReport {
    /// Human-readable table.
    pub fn to_text(&self) -> String {
        let f = |v: Option<f64>| v.map_or("       –".to_string(), |x| format!("{x:8.2}"));
        let mut s = format!(
            "CRLB, config {} (window {} px; noise: {})\n    z [nm]   σx [nm]  σy [nm]  σz [nm]\n",
            self.config,
            self.roi_px,
            self.noise.describe()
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

    /// The thesis instrument (demo setup optics: 0.5 NA, air, 532 nm, α = 3 waves, channels at ∓3850 nm).
    fn thesis_biplane() -> Vec<ChannelOptics> {
        let base = PupilParams::cubic(0.5, 1.0, 532.0, 3.0, 0.0);
        channels_for(CrlbConfig::Biplane, &base, [-3850.0, 3850.0])
    }

    fn thesis_params(z_min_nm: f64, z_max_nm: f64, roi_px: Option<usize>) -> CrlbParams {
        CrlbParams {
            pixel_nm: 162.5,
            photons: 4000.0,
            background: 1.0,
            z_min_nm,
            z_max_nm,
            z_step_nm: 6000.0,
            roi_px,
            nuisance: false,
            noise: PixelNoise::POISSON,
        }
    }

    fn axes(r: &CrlbReport, i: usize) -> [f64; 3] {
        [r.sigma_x_nm[i], r.sigma_y_nm[i], r.sigma_z_nm[i]].map(|v| v.expect("finite bound"))
    }

    #[test]
    fn window_bound_grows_with_smaller_windows_and_reaches_the_infinite_plane() {
        // Depths −12, −6, 0, +6, +12 µm: the range ends put one channel 16 µm out of focus.
        let ch = thesis_biplane();
        let inf = compute("biplane", &ch, &thesis_params(-12000.0, 12000.0, None)).unwrap();
        let run = |w| compute("biplane", &ch, &thesis_params(-12000.0, 12000.0, Some(w))).unwrap();
        // A window larger than the model's domain holds every pixel with signal: the infinite-plane bound.
        assert!(inf.roi_px < 1000, "domain {} px", inf.roi_px);
        let huge = run(1001);
        let sides = [15, 31, 61, 127];
        let nested: Vec<CrlbReport> = sides.iter().map(|&w| run(w)).collect();
        for i in 0..inf.z_nm.len() {
            let a = axes(&inf, i);
            let h = axes(&huge, i);
            for k in 0..3 {
                assert!(
                    (h[k] / a[k] - 1.0).abs() < 0.01,
                    "z {} axis {k}: {h:?} vs {a:?}",
                    inf.z_nm[i]
                );
            }
            // Windows with the same centre pixel are nested: each larger one has strictly more information, and
            // none more than the infinite plane (127 px is within 0.1 % of it at z = 0).
            let mut prev = [f64::INFINITY; 3];
            for (w, r) in sides.iter().zip(&nested) {
                let b = axes(r, i);
                for k in 0..3 {
                    assert!(
                        b[k] < prev[k] && b[k] > a[k] * (1.0 - 1e-9),
                        "z {} w {w} axis {k}: {b:?}, {prev:?}, inf {a:?}",
                        inf.z_nm[i]
                    );
                }
                prev = b;
            }
            // A window centred on the image keeps the main lobe: a 31 px window is within 3.5× the
            // infinite-plane bound (a window on the ray box of the whole range gave ≈ 100× at the ends).
            let b31 = axes(&nested[1], i);
            for k in 0..3 {
                assert!(
                    b31[k] < 3.5 * a[k],
                    "z {} axis {k}: {b31:?} vs {a:?}",
                    inf.z_nm[i]
                );
            }
        }
    }

    #[test]
    fn window_bound_does_not_depend_on_the_requested_depth_range() {
        // The window follows the image at each depth, so the bound at +6 µm is the same whether the range is
        // that one depth or −18 … +18 µm (the PSF's ray box, and hence the model domain, differ a lot; the
        // domain's period changes the pupil sampling, which moves the bound by ≈ 0.5 %).
        let ch = thesis_biplane();
        let one = compute("biplane", &ch, &thesis_params(6000.0, 6000.0, Some(45))).unwrap();
        let wide = compute("biplane", &ch, &thesis_params(-18000.0, 18000.0, Some(45))).unwrap();
        let i = wide.z_nm.iter().position(|&z| z == 6000.0).unwrap();
        let (a, b) = (axes(&one, 0), axes(&wide, i));
        for k in 0..3 {
            assert!((a[k] / b[k] - 1.0).abs() < 0.02, "axis {k}: {a:?} vs {b:?}");
        }
    }

    #[test]
    fn window_bound_is_symmetric_for_symmetric_channels() {
        // The cubic PSF at defocus −d equals the one at +d (the pupil phase is odd under k → −k, d → −d), so with
        // channels at ∓3850 nm the biplane bound at −z equals the one at +z; σx = σy by the mask's symmetry.
        let ch = thesis_biplane();
        let r = compute("biplane", &ch, &thesis_params(-12000.0, 12000.0, Some(61))).unwrap();
        let n = r.z_nm.len();
        for i in 0..n {
            let (a, b) = (axes(&r, i), axes(&r, n - 1 - i));
            for k in 0..3 {
                assert!(
                    (a[k] / b[k] - 1.0).abs() < 1e-6,
                    "z {}: {a:?} vs {b:?}",
                    r.z_nm[i]
                );
            }
            assert!((a[0] / a[1] - 1.0).abs() < 1e-6, "{a:?}");
        }
        assert!(compute("biplane", &ch, &thesis_params(0.0, 0.0, Some(0))).is_err());
        assert!(compute(
            "biplane",
            &ch,
            &thesis_params(0.0, 0.0, Some(MAX_ROI_PX + 1))
        )
        .is_err());
    }

    #[test]
    fn poisson_bound_is_unchanged_by_the_noise_model() {
        // Numbers of the Poisson-only implementation before camera noise was added (built-in setup, 4000
        // photons, background 1): with PixelNoise::POISSON the bound must be the same to the last digits.
        let setup = crate::instrument::setup::Setup::demo();
        let offsets = [
            setup.channels[0].focus_offset_nm,
            setup.channels[1].focus_offset_nm,
        ];
        let pupil = crate::instrument::simulate::pupil_from_setup(&setup);
        let ch = channels_for(CrlbConfig::Biplane, &pupil, offsets);
        let window = compute("biplane", &ch, &thesis_params(-6000.0, 6000.0, Some(31))).unwrap();
        let mut p = thesis_params(-6000.0, 6000.0, None);
        p.nuisance = true;
        let nuisance = compute("biplane", &ch, &p).unwrap();
        let before = [
            (&window, 15.20415825197634, 10.170733509586656),
            (&window, 126.11990238161258, 112.84147993170801),
            (&nuisance, 9.127223228172987, 6.484429949676598),
            (&nuisance, 90.31585977634805, 76.11287602299475),
        ];
        for (i, (r, at_6um, at_0)) in before.into_iter().enumerate() {
            let got = if i % 2 == 0 {
                &r.sigma_x_nm
            } else {
                &r.sigma_z_nm
            };
            for (g, e) in [(got[0], at_6um), (got[1], at_0)] {
                let g = g.expect("finite bound");
                assert!((g / e - 1.0).abs() < 1e-13, "{g} vs {e}");
            }
        }
        // Camera noise only adds variance: every bound grows.
        let mut p = thesis_params(-6000.0, 6000.0, Some(31));
        p.noise = PixelNoise::from_camera(&setup.camera);
        let noisy = compute("biplane", &ch, &p).unwrap();
        for i in 0..3 {
            let (a, b) = (axes(&noisy, i), axes(&window, i));
            assert!((0..3).all(|k| a[k] > b[k]), "{a:?} vs {b:?}");
        }
        let mut p = thesis_params(0.0, 0.0, None);
        p.noise.read_noise_e = f64::NAN;
        assert!(compute("biplane", &ch, &p).is_err());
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
            noise: PixelNoise::POISSON,
        };
        let r = compute("clear", &ch, &params).unwrap();
        assert!(r.sigma_z_nm[1].is_none(), "{:?}", r.sigma_z_nm);
        assert!(r.sigma_z_nm[0].is_some() && r.sigma_x_nm[1].is_some());
        // Symmetric about focus.
        let (a, b) = (r.sigma_z_nm[0].unwrap(), r.sigma_z_nm[2].unwrap());
        assert!((a / b - 1.0).abs() < 1e-6);
    }
}

#[cfg(test)]
mod diag_mask;
