//! Instrument design: the Cramér–Rao bound over a grid of cubic-mask strengths α × biplane separations δ.
//!
//! For every (α, δ) the instrument is the biplane of [`crate::instrument::crlb`] with the channel focal planes
//! at −δ/2 and +δ/2 about the nominal focus, the emitter's photons split 50/50 between them, the background per
//! pixel and channel, and the rest of the optics from the setup's pupil. For each design the sweep reports the
//! bound per depth and its mean per axis over the depth range, the disparity responsivity and the usable depth
//! range; over the grid, the design of least mean σz and the Pareto front of mean σxy against mean σz.
//!
//! Shared work: both channels of a design have the same pupil, and the Fisher information of one channel only
//! depends on the emitter's defocus from that channel's focal plane. So each α plans one [`PsfModel`] over the
//! defocus range of the whole grid, the one-channel Fisher matrix is computed once per (α, distinct defocus
//! `z ∓ δ/2`) in one parallel pass over all of them, and every (δ, z) adds two of them: a δ costs two 3 × 3
//! additions per depth. With δ/2 on the depth grid (e.g. δ in steps of 2·Δz) the distinct defocus values are
//! just the depth grid extended by δ_max/2 at both ends.
//!
//! Disparity: each channel's image translates with defocus; its translation `t(d)` is the peak of the
//! cross-correlation of the PSF at defocus `d` with a reference PSF of the same pupil
//! ([`PsfModel::correlation_shift_between`], as the thesis measured it, §4.2). The reference is the PSF at
//! the defocus where the pupil's own built-in defocus is cancelled ([`compensated_defocus_nm`]): the in-focus
//! PSF (d = 0) for a centred aperture, d₀ = −W₀/c for a decentred one, whose PSF at d = 0 is already
//! defocused by W₀. The search starts from [`predicted_translation_nm`] (the quadratic cubic-PSF law, relative
//! to the reference). The reference is common to both channels
//! and cancels in the disparity of a design at depth z, `t(z − δ/2) − t(z + δ/2)` (channel 2 minus
//! channel 1) projected on the mask's diagonal, along which the cubic PSF moves; what it decides is that the
//! correlation compares like shapes and locks onto the main lobe. The responsivity is the magnitude of the
//! least-squares slope of disparity against z over the depth range (nm of disparity per nm of depth); the
//! usable range is the longest run of consecutive depths over which the disparity is strictly monotonic (in
//! the slope's direction) and σz exists and is at most [`DesignParams::sigma_z_limit_nm`].
//!
//! The shifted-aperture design ([`Aperture::Shifted`], thesis §2.1 and §2.5) decentres the aperture by
//! `shift` pupil radii along `angle_rad` in the mask's axes, as `ckm crlb --config biplane-shifted-aperture`.

use std::collections::BTreeMap;

use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::Serialize;

use crate::instrument::crlb::{
    bounds_from_fisher, channel_fisher, channels_for, compute, depths, mean_defined, window_for,
    CrlbConfig, CrlbError, CrlbMean, CrlbParams, CrlbReport, PixelNoise, Window,
};
use crate::instrument::psf::{
    predicted_cubic_shift_nm, PsfModel, PsfScratch, PsfSpectrum, PupilParams,
};

/// Most mask strengths in one sweep.
pub const MAX_ALPHAS: usize = 64;
/// Most separations in one sweep.
pub const MAX_SEPARATIONS: usize = 256;
/// Most distinct channel defocus values per mask strength (the PSF work of one α).
pub const MAX_DEFOCUS_VALUES: usize = 20_000;

/// The aperture of every design of a sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Aperture {
    /// Centred on the mask.
    Clear,
    /// Decentred by `shift` pupil radii along `angle_rad` in the mask's axes (thesis §2.1).
    Shifted {
        /// Decentre (pupil radii).
        shift: f64,
        /// Direction in the mask's axes (rad); π/4 = the diagonal that compensates defocus.
        angle_rad: f64,
    },
}

impl Aperture {
    /// Name on the command line and in JSON (`clear`, `shifted`).
    pub fn name(&self) -> &'static str {
        match self {
            Aperture::Clear => "clear",
            Aperture::Shifted { .. } => "shifted",
        }
    }

    /// The bound's configuration of this aperture with the two channels of a biplane.
    pub fn config(&self) -> CrlbConfig {
        match *self {
            Aperture::Clear => CrlbConfig::Biplane,
            Aperture::Shifted { shift, angle_rad } => {
                CrlbConfig::BiplaneShiftedAperture { shift, angle_rad }
            }
        }
    }
}

/// Conditions of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct DesignParams {
    /// Cubic mask strengths α (waves at the pupil edge, ≥ 0).
    pub alphas_waves: Vec<f64>,
    /// Distances δ between the two channel focal planes (nm, ≥ 0); channel 1 at −δ/2, channel 2 at +δ/2.
    pub separations_nm: Vec<f64>,
    /// Aperture of every design.
    pub aperture: Aperture,
    /// Pixel size (nm, object side).
    pub pixel_nm: f64,
    /// Signal photons per emitter, total over both channels (split 50/50).
    pub photons: f64,
    /// Background photons per pixel, per channel.
    pub background: f64,
    /// First depth (nm, from the nominal focus).
    pub z_min_nm: f64,
    /// Last depth (nm), inclusive when on the step grid.
    pub z_max_nm: f64,
    /// Depth step (nm).
    pub z_step_nm: f64,
    /// Window side (px) as in [`CrlbParams::roi_px`]; `None` = the infinite-plane bound.
    pub roi_px: Option<usize>,
    /// Camera noise on top of the shot noise.
    pub noise: PixelNoise,
    /// Largest σz (nm) of a usable depth.
    pub sigma_z_limit_nm: f64,
}

impl DesignParams {
    /// The bound's conditions of one design (photons, background, depths, window, noise).
    pub fn crlb_params(&self) -> CrlbParams {
        CrlbParams {
            pixel_nm: self.pixel_nm,
            photons: self.photons,
            background: self.background,
            z_min_nm: self.z_min_nm,
            z_max_nm: self.z_max_nm,
            z_step_nm: self.z_step_nm,
            roi_px: self.roi_px,
            nuisance: false,
            noise: self.noise,
        }
    }
}

/// One (α, δ) design of a sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DesignPoint {
    /// Mask strength (waves).
    pub alpha_waves: f64,
    /// Separation of the channel focal planes (nm).
    pub separation_nm: f64,
    /// σx per depth (nm), `None` where the Fisher matrix is singular.
    pub sigma_x_nm: Vec<Option<f64>>,
    /// σy per depth (nm).
    pub sigma_y_nm: Vec<Option<f64>>,
    /// σz per depth (nm).
    pub sigma_z_nm: Vec<Option<f64>>,
    /// Means over the depths where the bound exists (nm), as `ckm crlb`'s.
    pub mean: CrlbMean,
    /// Mean of σxy = √((σx² + σy²)/2) over the depths where it exists (nm).
    pub mean_sigma_xy_nm: Option<f64>,
    /// Disparity per depth along the mask diagonal (nm, channel 2 minus channel 1).
    pub disparity_nm: Vec<f64>,
    /// |least-squares slope| of disparity against depth (nm/nm); `None` if the disparity is not finite.
    pub responsivity: Option<f64>,
    /// Longest depth interval (nm) with monotonic disparity and σz ≤ the limit; `None` if no depth qualifies.
    pub usable_range_nm: Option<[f64; 2]>,
    /// True if σz exists at every depth (only such designs can be the optimum).
    pub complete: bool,
}

/// The result of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct DesignReport {
    /// The sweep's conditions.
    pub params: DesignParams,
    /// Depths (nm).
    pub z_nm: Vec<f64>,
    /// The designs, α-major: index `ia · separations + id`.
    pub points: Vec<DesignPoint>,
    /// Index of the design of least mean σz among the complete ones.
    pub optimum: Option<usize>,
    /// Indices of the Pareto front of (mean σxy, mean σz) among the complete designs, by increasing σz.
    pub pareto: Vec<usize>,
    /// Per α: the defocus (nm) of the PSF the channels' translations are measured against
    /// ([`compensated_defocus_nm`] within the grid's defocus range; 0 for a centred aperture).
    pub reference_defocus_nm: Vec<f64>,
    /// Distinct channel defocus values whose PSF work the grid shared, summed over α.
    pub defocus_evaluations: usize,
}

/// Run the sweep for the setup's pupil `base` (its α is replaced by each of the grid's).
///
/// # Errors
/// Invalid parameters (empty or oversized grids, negative or non-finite α or δ, the bound's conditions as in
/// [`crate::instrument::crlb::compute`], a non-positive σz limit) or PSF planning errors.
pub fn sweep(base: &PupilParams, params: &DesignParams) -> Result<DesignReport, CrlbError> {
    let bad = |name, problem: String| Err(CrlbError::Parameter { name, problem });
    let zs = depths(&params.crlb_params())?;
    let (na, nd) = (params.alphas_waves.len(), params.separations_nm.len());
    if na == 0 || na > MAX_ALPHAS {
        return bad(
            "--alpha-waves",
            format!("need 1 … {MAX_ALPHAS} values, got {na}"),
        );
    }
    if nd == 0 || nd > MAX_SEPARATIONS {
        return bad(
            "--separation-nm",
            format!("need 1 … {MAX_SEPARATIONS} values, got {nd}"),
        );
    }
    if let Some(a) = params
        .alphas_waves
        .iter()
        .find(|a| !(a.is_finite() && **a >= 0.0))
    {
        return bad("--alpha-waves", format!("must be finite and ≥ 0, got {a}"));
    }
    if let Some(d) = params
        .separations_nm
        .iter()
        .find(|d| !(d.is_finite() && **d >= 0.0))
    {
        return bad(
            "--separation-nm",
            format!("must be finite and ≥ 0, got {d}"),
        );
    }
    if !(params.sigma_z_limit_nm.is_finite() && params.sigma_z_limit_nm > 0.0) {
        return bad(
            "--sigma-z-limit-nm",
            format!("must be > 0, got {}", params.sigma_z_limit_nm),
        );
    }
    // Distinct defocus values z ∓ δ/2 of the grid, keyed to 1e-3 nm.
    let key = |d: f64| (d * 1000.0).round() as i64;
    let mut defocus: BTreeMap<i64, f64> = BTreeMap::new();
    for &z in &zs {
        for &sep in &params.separations_nm {
            for d in [z + 0.5 * sep, z - 0.5 * sep] {
                defocus.entry(key(d)).or_insert(d);
            }
        }
        // Checked as the set grows, so that an oversized grid fails before it fills memory.
        if defocus.len() > MAX_DEFOCUS_VALUES {
            return bad(
                "--separation-nm",
                format!(
                    "more than {MAX_DEFOCUS_VALUES} distinct channel defocus values (z ∓ δ/2); fewer depths or \
                     separations, or δ/2 on the depth grid"
                ),
            );
        }
    }
    let dvals: Vec<f64> = defocus.values().copied().collect();
    let (dmin, dmax) = (dvals[0].min(0.0), dvals[dvals.len() - 1].max(0.0));
    // One PSF model per α, planned in parallel.
    let plans = params
        .alphas_waves
        .par_iter()
        .map(|&alpha| AlphaPlan::new(base, alpha, params, (dmin, dmax)))
        .collect::<Result<Vec<_>, CrlbError>>()?;
    // Every (α, distinct defocus) in one parallel pass: the channel's Fisher matrix and translation. Jobs
    // are α-major, so a thread keeps the scratch of one model while it works through that α.
    let nv = dvals.len();
    let jobs: Vec<(usize, f64)> = (0..na)
        .flat_map(|ia| dvals.iter().map(move |&d| (ia, d)))
        .collect();
    let per_defocus: Vec<(DMatrix<f64>, (f64, f64))> = jobs
        .par_iter()
        .map_init(
            || (0..na).map(|_| None).collect::<Vec<Option<PsfScratch>>>(),
            |slots, &(ia, d)| {
                let plan = &plans[ia];
                if slots[ia].is_none() {
                    slots.iter_mut().for_each(|s| *s = None);
                }
                let s = slots[ia].get_or_insert_with(|| plan.model.scratch());
                plan.channel(d, params, s)
            },
        )
        .collect();
    let mut points = Vec::with_capacity(na * nd);
    for (ia, plan) in plans.iter().enumerate() {
        let at = |d: f64| {
            let i = dvals
                .binary_search_by_key(&key(d), |&v| key(v))
                .unwrap_or(0);
            &per_defocus[ia * nv + i]
        };
        // Mask diagonal in the lab frame: the direction of the cubic PSF's translation.
        let diag = plan.pupil.cubic_angle_rad + std::f64::consts::FRAC_PI_4;
        let (ux, uy) = (diag.cos(), diag.sin());
        for &sep in &params.separations_nm {
            let mut sx = Vec::with_capacity(zs.len());
            let mut sy = Vec::with_capacity(zs.len());
            let mut sz = Vec::with_capacity(zs.len());
            let mut disparity = Vec::with_capacity(zs.len());
            for &z in &zs {
                // Channel 1 (focal plane −δ/2) sees defocus z + δ/2, channel 2 (+δ/2) sees z − δ/2.
                let (f1, t1) = at(z + 0.5 * sep);
                let (f2, t2) = at(z - 0.5 * sep);
                let b = bounds_from_fisher(&(f1 + f2));
                sx.push(b[0]);
                sy.push(b[1]);
                sz.push(b[2]);
                disparity.push((t2.0 - t1.0) * ux + (t2.1 - t1.1) * uy);
            }
            points.push(point(plan.alpha, sep, &zs, sx, sy, sz, disparity, params));
        }
    }
    let optimum = points
        .iter()
        .enumerate()
        .filter(|(_, p)| p.complete)
        .filter_map(|(i, p)| p.mean.sigma_z_nm.map(|v| (i, v)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i);
    let pareto = pareto_front(&points);
    Ok(DesignReport {
        params: params.clone(),
        z_nm: zs,
        points,
        optimum,
        pareto,
        reference_defocus_nm: plans.iter().map(|p| p.reference_nm).collect(),
        defocus_evaluations: nv * na,
    })
}

/// The PSF work of one mask strength: its pupil, one model over the grid's defocus range, and the spectrum
/// the channels' translations are measured against.
struct AlphaPlan {
    alpha: f64,
    pupil: PupilParams,
    model: PsfModel,
    window: Window,
    /// Defocus (nm) of the reference PSF.
    reference_nm: f64,
    reference: PsfSpectrum,
}

impl AlphaPlan {
    fn new(
        base: &PupilParams,
        alpha: f64,
        params: &DesignParams,
        (dmin, dmax): (f64, f64),
    ) -> Result<Self, CrlbError> {
        let mut pupil = *base;
        pupil.cubic_alpha_waves = alpha;
        // The same pupil conventions as `ckm crlb` (decentre, kept aberrations); both channels share it.
        let pupil = channels_for(params.aperture.config(), &pupil, [0.0, 0.0])[0].pupil;
        let model = PsfModel::new(&pupil, params.pixel_nm, dmin, dmax, 0)?;
        let (window, _) = window_for(params.roi_px, model.domain_px())?;
        let reference_nm = compensated_defocus_nm(&pupil).clamp(dmin, dmax);
        let reference = model.spectrum(reference_nm, false, &mut model.scratch());
        Ok(AlphaPlan {
            alpha,
            pupil,
            model,
            window,
            reference_nm,
            reference,
        })
    }

    /// One channel at defocus `d` (nm): its Fisher matrix (x, y, z) and its translation relative to the
    /// reference PSF (nm, lab axes).
    fn channel(
        &self,
        d: f64,
        params: &DesignParams,
        s: &mut PsfScratch,
    ) -> (DMatrix<f64>, (f64, f64)) {
        let m = &self.model;
        let spec = m.spectrum(d, true, s);
        let f = channel_fisher(
            m,
            &spec,
            0.5 * params.photons,
            params.background,
            &params.noise,
            self.window,
            m.domain_px(),
            None,
            s,
        );
        let guess = predicted_translation_nm(&self.pupil, d, self.reference_nm);
        (
            f,
            m.correlation_shift_between(&spec, &self.reference, guess),
        )
    }
}

/// Defocus (nm) at which the emitter's defocus cancels the defocus the decentred aperture builds into the
/// cubic mask (0 for a centred aperture). Over a disc decentred by `(t_u, t_v)` pupil radii in the mask's axes
/// the cubic `α(u³ + v³)` holds the quadratic `3α(t_u·u″² + t_v·v″²)` about the disc's centre, whose defocus
/// part is `W₀ = 1.5·α·(t_u + t_v)·ρ″²`; the emitter's exact defocus phase `d·(K_z − n/λ)` over the same disc
/// has the defocus part `c″·d·ρ″²` (least squares over the disc with a piston and tilts; c″ < 0, larger than
/// the centred disc's [`crate::instrument::psf::effective_defocus_coefficient`] because the disc reaches higher angles). They cancel
/// at `d = −W₀/c″`, where the PSF is the compact in-focus cubic PSF (thesis §2.1).
pub fn compensated_defocus_nm(p: &PupilParams) -> f64 {
    let (sx, sy) = p.aperture_shift;
    let (s, c) = p.cubic_angle_rad.sin_cos();
    let (tu, tv) = (c * sx + s * sy, -s * sx + c * sy);
    let w0 = 1.5 * p.cubic_alpha_waves * (tu + tv);
    if w0 == 0.0 {
        return 0.0;
    }
    // Least squares on a uniform grid over the disc: tilts are orthogonal to ρ″² and the piston there, so
    // the ρ″² coefficient is cov(f, ρ″²)/var(ρ″²).
    let (kna, kn) = (p.k_na(), p.immersion_index / p.wavelength_nm);
    let m = 200;
    let mut pts = Vec::with_capacity(m * m);
    for i in 0..m {
        for j in 0..m {
            let u = 2.0 * (i as f64 + 0.5) / m as f64 - 1.0;
            let v = 2.0 * (j as f64 + 0.5) / m as f64 - 1.0;
            let r2 = u * u + v * v;
            if r2 <= 1.0 {
                let (kx, ky) = (kna * (sx + u), kna * (sy + v));
                let f = (kn * kn - kx * kx - ky * ky).max(0.0).sqrt() - kn;
                pts.push((r2, f));
            }
        }
    }
    let n = pts.len() as f64;
    let (mr, mf) = pts
        .iter()
        .fold((0.0, 0.0), |a, (r, f)| (a.0 + r / n, a.1 + f / n));
    let (cov, var) = pts.iter().fold((0.0, 0.0), |a, (r, f)| {
        (a.0 + (r - mr) * (f - mf), a.1 + (r - mr) * (r - mr))
    });
    let cd = cov / var;
    if cd.is_finite() && cd != 0.0 {
        -w0 / cd
    } else {
        0.0
    }
}

/// Predicted translation (nm, lab axes) of the PSF at defocus `d_nm` relative to the PSF at `ref_nm`, scaled
/// by 0.9 (which starts the correlation search on the main lobe): the difference of the cubic PSF's quadratic
/// law ([`predicted_cubic_shift_nm`]) at the two. The law holds about d = 0 for a decentred aperture too: the
/// main lobe is the fold of the rays at the pupil point u* = −W/(3α) (W = c·d), which moves across the pupil
/// with defocus, and its position λW²/(3α·NA) does not depend on which part of the pupil the aperture
/// transmits (the decentre's chief-ray walk and the quadratic about d₀ add up to it) as long as u* lies
/// inside the aperture.
pub fn predicted_translation_nm(p: &PupilParams, d_nm: f64, ref_nm: f64) -> (f64, f64) {
    let (g, r) = (
        predicted_cubic_shift_nm(p, d_nm),
        predicted_cubic_shift_nm(p, ref_nm),
    );
    (0.9 * (g.0 - r.0), 0.9 * (g.1 - r.1))
}

/// The bound of the current setup under the sweep's conditions and aperture: the setup's pupil `base` (its own
/// α) with its channels' focus offsets, computed exactly as `ckm crlb` does.
///
/// # Errors
/// As [`crate::instrument::crlb::compute`].
pub fn current_setup(
    base: &PupilParams,
    offsets_nm: [f64; 2],
    params: &DesignParams,
) -> Result<CrlbReport, CrlbError> {
    let config = params.aperture.config();
    let channels = channels_for(config, base, offsets_nm);
    compute(config.name(), &channels, &params.crlb_params())
}

/// Assemble one design from its per-depth bounds and disparities.
#[allow(clippy::too_many_arguments)]
fn point(
    alpha: f64,
    sep: f64,
    zs: &[f64],
    sx: Vec<Option<f64>>,
    sy: Vec<Option<f64>>,
    sz: Vec<Option<f64>>,
    disparity: Vec<f64>,
    params: &DesignParams,
) -> DesignPoint {
    let sxy: Vec<Option<f64>> = sx
        .iter()
        .zip(&sy)
        .map(|(a, b)| match (a, b) {
            (Some(a), Some(b)) => Some(((a * a + b * b) / 2.0).sqrt()),
            _ => None,
        })
        .collect();
    let slope = ls_slope(zs, &disparity);
    let usable = usable_range(zs, &sz, &disparity, slope, params.sigma_z_limit_nm);
    DesignPoint {
        alpha_waves: alpha,
        separation_nm: sep,
        mean: CrlbMean {
            sigma_x_nm: mean_defined(&sx),
            sigma_y_nm: mean_defined(&sy),
            sigma_z_nm: mean_defined(&sz),
        },
        mean_sigma_xy_nm: mean_defined(&sxy),
        complete: sz.iter().all(|v| v.is_some()),
        responsivity: slope.map(f64::abs),
        usable_range_nm: usable,
        sigma_x_nm: sx,
        sigma_y_nm: sy,
        sigma_z_nm: sz,
        disparity_nm: disparity,
    }
}

/// Least-squares slope of `y` against `x`; `None` with fewer than two points or non-finite values.
fn ls_slope(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len() as f64;
    if x.len() < 2 || y.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|a| (a - mx) * (a - mx)).sum();
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// Longest run of consecutive depths with σz ≤ `limit` and disparity strictly monotonic in the direction of
/// `slope`, as `[first, last]` depth (nm).
fn usable_range(
    zs: &[f64],
    sz: &[Option<f64>],
    disparity: &[f64],
    slope: Option<f64>,
    limit: f64,
) -> Option<[f64; 2]> {
    let sign = slope.map_or(1.0, f64::signum);
    let ok = |i: usize| sz[i].is_some_and(|v| v <= limit) && disparity[i].is_finite();
    let mut best: Option<(usize, usize)> = None;
    let mut start: Option<usize> = None;
    for i in 0..zs.len() {
        if !ok(i) {
            start = None;
            continue;
        }
        let s = match start {
            Some(s) if sign * (disparity[i] - disparity[i - 1]) > 0.0 => s,
            _ => i,
        };
        start = Some(s);
        if best.is_none_or(|(a, b)| i - s > b - a) {
            best = Some((s, i));
        }
    }
    best.map(|(a, b)| [zs[a], zs[b]])
}

/// Complete designs not dominated in (mean σxy, mean σz), by increasing mean σz.
fn pareto_front(points: &[DesignPoint]) -> Vec<usize> {
    let mut c: Vec<(usize, f64, f64)> = points
        .iter()
        .enumerate()
        .filter(|(_, p)| p.complete)
        .filter_map(|(i, p)| Some((i, p.mean.sigma_z_nm?, p.mean_sigma_xy_nm?)))
        .collect();
    c.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.2.total_cmp(&b.2)));
    let mut front = Vec::new();
    let mut best_xy = f64::INFINITY;
    for (i, _, xy) in c {
        if xy < best_xy {
            front.push(i);
            best_xy = xy;
        }
    }
    front
}

/// The mean bound per axis in the JSON of a sweep (nm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AxisMeans {
    /// Mean σx (nm).
    pub x: Option<f64>,
    /// Mean σy (nm).
    pub y: Option<f64>,
    /// Mean σz (nm).
    pub z: Option<f64>,
}

impl From<CrlbMean> for AxisMeans {
    fn from(m: CrlbMean) -> Self {
        AxisMeans {
            x: m.sigma_x_nm,
            y: m.sigma_y_nm,
            z: m.sigma_z_nm,
        }
    }
}

/// One grid entry of the JSON of a sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GridEntry {
    /// Mask strength (waves).
    pub alpha_waves: f64,
    /// Separation of the channel focal planes (nm).
    pub separation_nm: f64,
    /// Mean bound per axis over the depth range (nm).
    pub mean_crlb_nm: AxisMeans,
    /// Disparity responsivity (nm of disparity per nm of depth).
    pub responsivity: Option<f64>,
    /// Usable depth range `[lo, hi]` (nm).
    pub usable_range_nm: Option<[f64; 2]>,
}

/// The optimum in the JSON of a sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OptimumEntry {
    /// Mask strength (waves).
    pub alpha_waves: f64,
    /// Separation of the channel focal planes (nm).
    pub separation_nm: f64,
    /// Mean bound per axis over the depth range (nm).
    pub mean_crlb_nm: AxisMeans,
}

/// The conditions in the JSON of a sweep (units in the names).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Conditions {
    /// Mask strengths (waves).
    pub alpha_waves: Vec<f64>,
    /// Separations (nm).
    pub separation_nm: Vec<f64>,
    /// `clear` or `shifted`.
    pub aperture: &'static str,
    /// Aperture decentre (pupil radii), 0 for `clear`.
    pub aperture_shift: f64,
    /// Direction of the decentre in the mask's axes (degrees).
    pub aperture_shift_angle_deg: f64,
    /// First depth (nm).
    pub z_min_nm: f64,
    /// Last depth (nm).
    pub z_max_nm: f64,
    /// Depth step (nm).
    pub z_step_nm: f64,
    /// Signal photons, total over both channels (split 50/50).
    pub photons: f64,
    /// Background photons per pixel, per channel.
    pub background: f64,
    /// Pixel size (nm, object side).
    pub pixel_nm: f64,
    /// Window side (px); `null` = the infinite-plane bound.
    pub roi_px: Option<usize>,
    /// Pixel noise of the bound.
    pub noise: PixelNoise,
    /// σz limit of a usable depth (nm).
    pub sigma_z_limit_nm: f64,
}

/// The JSON document of a sweep: `{"conditions", "grid", "optimum"}` (`ckm design --json`, `POST /v1/design`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DesignSummary {
    /// The sweep's conditions.
    pub conditions: Conditions,
    /// Every design, α-major.
    pub grid: Vec<GridEntry>,
    /// The design of least mean σz; `null` if no design has a bound at every depth.
    pub optimum: Option<OptimumEntry>,
}

impl DesignReport {
    /// The JSON document of the sweep.
    pub fn summary(&self) -> DesignSummary {
        let p = &self.params;
        let (shift, angle) = match p.aperture {
            Aperture::Clear => (0.0, 0.0),
            Aperture::Shifted { shift, angle_rad } => (shift, angle_rad.to_degrees()),
        };
        DesignSummary {
            conditions: Conditions {
                alpha_waves: p.alphas_waves.clone(),
                separation_nm: p.separations_nm.clone(),
                aperture: p.aperture.name(),
                aperture_shift: shift,
                aperture_shift_angle_deg: angle,
                z_min_nm: p.z_min_nm,
                z_max_nm: p.z_max_nm,
                z_step_nm: p.z_step_nm,
                photons: p.photons,
                background: p.background,
                pixel_nm: p.pixel_nm,
                roi_px: p.roi_px,
                noise: p.noise,
                sigma_z_limit_nm: p.sigma_z_limit_nm,
            },
            grid: self
                .points
                .iter()
                .map(|q| GridEntry {
                    alpha_waves: q.alpha_waves,
                    separation_nm: q.separation_nm,
                    mean_crlb_nm: q.mean.into(),
                    responsivity: q.responsivity,
                    usable_range_nm: q.usable_range_nm,
                })
                .collect(),
            optimum: self.optimum.map(|i| {
                let q = &self.points[i];
                OptimumEntry {
                    alpha_waves: q.alpha_waves,
                    separation_nm: q.separation_nm,
                    mean_crlb_nm: q.mean.into(),
                }
            }),
        }
    }

    /// Human-readable summary: the optimum, the Pareto front, and (if given) the current setup's means.
    pub fn to_text(&self, current: Option<(&str, &CrlbMean)>) -> String {
        let f = |v: Option<f64>| v.map_or("      –".to_string(), |x| format!("{x:7.2}"));
        let p = &self.params;
        let mut s = format!(
            "Design sweep: {} α × {} δ, aperture {}, z {} … {} nm step {} nm, {} photons (50/50), \
             background {} e⁻/px/channel, noise {}; {} PSF evaluations\n",
            p.alphas_waves.len(),
            p.separations_nm.len(),
            p.aperture.name(),
            p.z_min_nm,
            p.z_max_nm,
            p.z_step_nm,
            p.photons,
            p.background,
            p.noise.describe(),
            self.defocus_evaluations
        );
        if p.aperture != Aperture::Clear {
            let refs: Vec<String> = self
                .reference_defocus_nm
                .iter()
                .map(|d| format!("{d:.0}"))
                .collect();
            s += &format!(
                "Disparity measured against each α's PSF at its compensated defocus (nm): {}\n",
                refs.join(", ")
            );
        }
        let head = "  α [waves]  δ [nm]   σx [nm] σy [nm] σz [nm] σxy [nm]  resp. [nm/nm]  usable z [nm]\n";
        let row = |q: &DesignPoint| {
            let usable = q
                .usable_range_nm
                .map_or("–".to_string(), |[a, b]| format!("{a:.0} … {b:.0}"));
            format!(
                "{:10.2} {:8.0} {} {} {} {}  {:>13}  {}\n",
                q.alpha_waves,
                q.separation_nm,
                f(q.mean.sigma_x_nm),
                f(q.mean.sigma_y_nm),
                f(q.mean.sigma_z_nm),
                f(q.mean_sigma_xy_nm),
                q.responsivity
                    .map_or("–".to_string(), |r| format!("{r:.4}")),
                usable
            )
        };
        match self.optimum {
            Some(i) => {
                s += &format!(
                    "\nOptimum (least mean σz, limit {} nm for the usable range):\n",
                    p.sigma_z_limit_nm
                );
                s += head;
                s += &row(&self.points[i]);
            }
            None => s += "\nNo design has a bound at every depth: no optimum.\n",
        }
        if !self.pareto.is_empty() {
            s += "\nPareto front of mean σxy vs mean σz:\n";
            s += head;
            for &i in &self.pareto {
                s += &row(&self.points[i]);
            }
        }
        if let Some((name, m)) = current {
            s += &format!(
                "\nCurrent setup ({name}): mean σx {} σy {} σz {} nm\n",
                f(m.sigma_x_nm),
                f(m.sigma_y_nm),
                f(m.sigma_z_nm)
            );
        }
        s
    }
}

mod figure;
pub use figure::{design_figure, FIGURE_SIZE_PX};

#[cfg(test)]
mod tests;
