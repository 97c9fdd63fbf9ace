//! Scalar high-NA pupil model of the cubic-phase-mask PSF (thesis Eq. 2.76), pixel-integrated and exact.
//!
//! ```text
//! PSF(x, y; d) = |F{ P(kx, ky) · exp(i·2π·[α(u'³ + v'³) + A(u² − v²) + S·Z₄₀(ρ)]) · exp(2πi·Kz·d) }|²
//! Kz = sqrt((n/λ)² − kx² − ky²),   u = kx/(NA/λ), v = ky/(NA/λ),   (u', v') = R(−mask angle)·(u, v)
//! ```
//! `P` is the circular aperture of radius NA/λ (optionally decentred by `aperture_shift` pupil radii, thesis
//! §2.1), `d` the defocus of the emitter relative to the channel's focal plane (object side, nm), `A` an optional
//! astigmatism and `S` an optional primary spherical aberration (waves, Zernike `6ρ⁴ − 6ρ² + 1`). Defocus uses the
//! exact `Kz`, not the paraxial `−λk²/(2n)`.
//!
//! ## How it is computed (and why it is exact)
//! The intensity is band-limited to `|f| < 2·NA/λ`. For one defocus the model computes, on a periodic domain of
//! `N × N` camera pixels (period `L = N·p`, chosen from ray bounds so that the whole PSF over the requested defocus
//! range fits in one period):
//! 1. the field `E` on a fine grid (`os` samples per pixel, `p/os < λ/(4NA)`) by one FFT of the sampled pupil
//!    (anti-aliased aperture edge);
//! 2. `|E|²` and its Fourier series (one more FFT) — exact, because the fine grid samples the band-limited
//!    intensity above Nyquist;
//! 3. the pixel-integrated spectrum `G(f) = Î(f)·p²·sinc(p·fx)·sinc(p·fy)` normalised so that `G(0) = 1`: the
//!    PSF integrates to one over the infinite plane, so a window that truncates it sums to less than one, by the
//!    amount [`PsfModel::render_roi`] reports.
//!
//! Rendering an emitter at any sub-pixel `(x, y)` is then a phase ramp on `G`, a fold onto the pixel grid and one
//! `N × N` inverse FFT: pixel integration and sub-pixel placement are exact (no oversample-and-bin error).
//! Derivatives with respect to `x`, `y` (ramp) and `z` (`∂E/∂d = F{P·2πi·Kz}`) are analytic.
//!
//! FFT plans are made once in [`PsfModel::new`]; [`PsfScratch`] holds every buffer, so rendering allocates
//! nothing. A model is `Sync`: share it across threads, one scratch per thread.

use std::f64::consts::PI;
use std::sync::Arc;

use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

use crate::util::geometry::Rect;

mod fft;
use fft::{fft2_t, fft2_t_out, wrapped};

/// Errors of the PSF model.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PsfError {
    /// A parameter is out of range or not finite.
    #[error("PSF parameter {name}: {problem}")]
    Parameter {
        /// Parameter name.
        name: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// The requested defocus range needs a domain larger than the limit.
    #[error("PSF domain of {needed} px exceeds the limit of {limit} px (defocus range too large for these optics)")]
    DomainTooLarge {
        /// Needed domain size (px).
        needed: usize,
        /// Limit (px).
        limit: usize,
    },
    /// Output buffer has the wrong size.
    #[error("output buffer holds {got} values, {expected} needed")]
    BufferSize {
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
}

/// Optical parameters of one imaging channel's pupil.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PupilParams {
    /// Numerical aperture.
    pub numerical_aperture: f64,
    /// Refractive index of the immersion / object medium.
    pub immersion_index: f64,
    /// Emission wavelength (nm, vacuum).
    pub wavelength_nm: f64,
    /// Peak cubic phase at the pupil edge (waves): phase = 2π·α·(u'³ + v'³).
    pub cubic_alpha_waves: f64,
    /// Rotation of the mask about the optical axis (rad).
    pub cubic_angle_rad: f64,
    /// Astigmatism (waves): phase = 2π·A·(u² − v²).
    pub astigmatism_waves: f64,
    /// Primary spherical aberration (waves): phase = 2π·S·(6ρ⁴ − 6ρ² + 1).
    pub spherical_waves: f64,
    /// Decentre of the aperture relative to the mask (pupil radii, lab axes x, y).
    pub aperture_shift: (f64, f64),
}

impl PupilParams {
    /// A cubic-mask pupil without other aberrations.
    pub fn cubic(na: f64, n: f64, wavelength_nm: f64, alpha_waves: f64, angle_rad: f64) -> Self {
        Self {
            numerical_aperture: na,
            immersion_index: n,
            wavelength_nm,
            cubic_alpha_waves: alpha_waves,
            cubic_angle_rad: angle_rad,
            astigmatism_waves: 0.0,
            spherical_waves: 0.0,
            aperture_shift: (0.0, 0.0),
        }
    }

    /// Pupil radius in spatial frequency, NA/λ (cycles/nm).
    pub fn k_na(&self) -> f64 {
        self.numerical_aperture / self.wavelength_nm
    }

    fn validate(&self) -> Result<(), PsfError> {
        let bad = |name, problem: String| Err(PsfError::Parameter { name, problem });
        let na = self.numerical_aperture;
        if !(na.is_finite() && na > 0.0) {
            return bad("numerical_aperture", format!("must be > 0, got {na}"));
        }
        let n = self.immersion_index;
        let (sx, sy) = self.aperture_shift;
        if !(sx.is_finite() && sy.is_finite()) {
            return bad("aperture_shift", "must be finite".into());
        }
        let reach = na * (1.0 + (sx * sx + sy * sy).sqrt());
        if !(n.is_finite() && reach < n) {
            return bad(
                "numerical_aperture",
                format!("aperture reaches NA {reach:.3} which must be < immersion index {n}"),
            );
        }
        if !(self.wavelength_nm.is_finite() && self.wavelength_nm > 0.0) {
            return bad(
                "wavelength_nm",
                format!("must be > 0, got {}", self.wavelength_nm),
            );
        }
        for (name, v) in [
            ("cubic_alpha_waves", self.cubic_alpha_waves),
            ("cubic_angle_rad", self.cubic_angle_rad),
            ("astigmatism_waves", self.astigmatism_waves),
            ("spherical_waves", self.spherical_waves),
        ] {
            if !v.is_finite() {
                return bad(name, format!("must be finite, got {v}"));
            }
        }
        Ok(())
    }

    /// Phase (waves) of the mask and aberrations at normalised pupil coordinates `(u, v)`, without defocus, and
    /// its gradient `(∂/∂u, ∂/∂v)`.
    fn base_phase(&self, u: f64, v: f64) -> (f64, f64, f64) {
        let (s, c) = self.cubic_angle_rad.sin_cos();
        // Mask coordinates: rotate the lab pupil coordinates by −angle.
        let up = c * u + s * v;
        let vp = -s * u + c * v;
        let a = self.cubic_alpha_waves;
        let cubic = a * (up * up * up + vp * vp * vp);
        // d/du of up = c, of vp = −s; d/dv of up = s, of vp = c.
        let dcu = a * 3.0 * (up * up * c - vp * vp * s);
        let dcv = a * 3.0 * (up * up * s + vp * vp * c);
        let am = self.astigmatism_waves;
        let ast = am * (u * u - v * v);
        let rho2 = u * u + v * v;
        let sp = self.spherical_waves;
        let sph = sp * (6.0 * rho2 * rho2 - 6.0 * rho2 + 1.0);
        let dsph = sp * (24.0 * rho2 - 12.0);
        (
            cubic + ast + sph,
            dcu + 2.0 * am * u + dsph * u,
            dcv - 2.0 * am * v + dsph * v,
        )
    }
}

/// Effective defocus coefficient (waves at the pupil edge per nm of defocus, negative): least-squares fit of the
/// exact defocus phase `d·(Kz(ρ) − n/λ)` by `a + c·ρ²·d` over the uniformly weighted unit pupil disc.
///
/// The paraxial value is `−NA²/(2·n·λ)`.
pub fn effective_defocus_coefficient(na: f64, n: f64, wavelength_nm: f64) -> f64 {
    // Quadrature over ρ with weight ρ dρ (the angular integral is a constant factor).
    let k = 2000;
    let kn = n / wavelength_nm;
    let kna = na / wavelength_nm;
    let (mut s0, mut s1, mut s2, mut f0, mut f1) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..k {
        let rho = (i as f64 + 0.5) / k as f64;
        let w = rho;
        let kr = kna * rho;
        let f = (kn * kn - kr * kr).sqrt() - kn;
        let r2 = rho * rho;
        s0 += w;
        s1 += w * r2;
        s2 += w * r2 * r2;
        f0 += w * f;
        f1 += w * f * r2;
    }
    // Normal equations for (a, c): [s0 s1; s1 s2]·[a; c] = [f0; f1].
    (s0 * f1 - s1 * f0) / (s0 * s2 - s1 * s1)
}

/// Predicted lateral translation (nm, lab axes) of the cubic PSF at defocus `d` from the quadratic law of thesis
/// Eq. 2.16, `|δx| = |δy| = λ·W²/(3·α·NA)` along the mask's diagonal, with `W` the effective defocus in waves.
pub fn predicted_cubic_shift_nm(p: &PupilParams, defocus_nm: f64) -> (f64, f64) {
    if p.cubic_alpha_waves == 0.0 {
        return (0.0, 0.0);
    }
    let w = effective_defocus_coefficient(p.numerical_aperture, p.immersion_index, p.wavelength_nm)
        * defocus_nm;
    let mag = p.wavelength_nm * w * w / (3.0 * p.cubic_alpha_waves * p.numerical_aperture);
    let (s, c) = p.cubic_angle_rad.sin_cos();
    // Mask axes (1, 1) rotated by +angle into the lab frame.
    (mag * (c - s), mag * (s + c))
}

/// Which quantity [`PsfModel::render_roi`] writes: the PSF or one of its derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deriv {
    /// The pixel-integrated PSF (fraction of the emitter's photons per pixel).
    Value,
    /// ∂/∂x of the emitter position (per nm).
    X,
    /// ∂/∂y of the emitter position (per nm).
    Y,
    /// ∂/∂z of the emitter depth (per nm; needs a spectrum made with the z derivative).
    Z,
}

/// The pixel-integrated spectrum of the PSF at one defocus (see the module docs).
#[derive(Debug, Clone)]
pub struct PsfSpectrum {
    /// Defocus (nm).
    pub defocus_nm: f64,
    band: usize,
    g: Vec<Complex64>,
    gz: Option<Vec<Complex64>>,
}

impl PsfSpectrum {
    /// True if the spectrum carries the z derivative.
    pub fn has_z_derivative(&self) -> bool {
        self.gz.is_some()
    }
}

/// Per-thread buffers for [`PsfModel`].
pub struct PsfScratch {
    field: Vec<Complex64>,
    field_z: Vec<Complex64>,
    tmp: Vec<Complex64>,
    aux: Vec<Complex64>,
    dom: Vec<Complex64>,
    fft: Vec<Complex64>,
    ramp_x: Vec<Complex64>,
    ramp_y: Vec<Complex64>,
    out: Vec<f64>,
    out_b: Vec<f64>,
}

/// One aperture sample of the pupil grid.
#[derive(Debug, Clone, Copy)]
struct PupilSample {
    /// Index into the `nf × nf` field (row-major, FFT order).
    index: usize,
    /// Amplitude (edge coverage fraction).
    amp: f64,
    /// Base phase (waves).
    phase: f64,
    /// `Kz − n/λ` (cycles/nm).
    kz: f64,
}

/// The PSF of one channel, planned for a pixel size and a defocus range.
pub struct PsfModel {
    params: PupilParams,
    pixel_nm: f64,
    os: usize,
    n: usize,
    nf: usize,
    period_nm: f64,
    band: usize,
    centre_nm: (f64, f64),
    samples: Vec<PupilSample>,
    /// Largest |row offset| of a pupil sample on the fine grid (the pupil's rows are `wrapped(pupil_rows)`).
    pupil_rows: usize,
    /// `1/(2π·max|Kz − n/λ|)` (nm): scales ∂I/∂d to the size of I when both share one FFT.
    z_scale_nm: f64,
    fft_f_inv: Arc<dyn Fft<f64>>,
    fft_f_fwd: Arc<dyn Fft<f64>>,
    fft_d_inv: Arc<dyn Fft<f64>>,
    scratch_len: usize,
}

impl std::fmt::Debug for PsfModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PsfModel")
            .field("params", &self.params)
            .field("pixel_nm", &self.pixel_nm)
            .field("oversampling", &self.os)
            .field("domain_px", &self.n)
            .field("band", &self.band)
            .finish()
    }
}

/// Largest domain the model accepts (px per side).
pub const MAX_DOMAIN_PX: usize = 1536;

/// Smallest number of pupil samples across the aperture diameter.
const MIN_PUPIL_SAMPLES: f64 = 48.0;

/// Next FFT-friendly size (factors 2, 3, 5 only) that is even and ≥ n.
pub fn fast_size(n: usize) -> usize {
    let mut m = n.max(2);
    loop {
        if m.is_multiple_of(2) {
            let mut r = m;
            for f in [2, 3, 5] {
                while r.is_multiple_of(f) {
                    r /= f;
                }
            }
            if r == 1 {
                return m;
            }
        }
        m += 1;
    }
}

impl PsfModel {
    /// Plan a PSF model for pixels of `pixel_nm` (object side) and emitters with defocus in
    /// `[defocus_min_nm, defocus_max_nm]`; the periodic domain is at least `min_domain_px` pixels wide.
    ///
    /// # Errors
    /// Invalid optics, non-finite range, or a domain above [`MAX_DOMAIN_PX`].
    pub fn new(
        params: &PupilParams,
        pixel_nm: f64,
        defocus_min_nm: f64,
        defocus_max_nm: f64,
        min_domain_px: usize,
    ) -> Result<Self, PsfError> {
        params.validate()?;
        if !(pixel_nm.is_finite() && pixel_nm > 0.0) {
            return Err(PsfError::Parameter {
                name: "pixel_nm",
                problem: format!("must be > 0, got {pixel_nm}"),
            });
        }
        if !(defocus_min_nm.is_finite()
            && defocus_max_nm.is_finite()
            && defocus_min_nm <= defocus_max_nm)
        {
            return Err(PsfError::Parameter {
                name: "defocus range",
                problem: format!("need finite min ≤ max, got [{defocus_min_nm}, {defocus_max_nm}]"),
            });
        }
        let lambda = params.wavelength_nm;
        let na = params.numerical_aperture;
        let kna = params.k_na();
        let kn = params.immersion_index / lambda;
        // Fine sampling: p/os below the intensity Nyquist interval λ/(4NA), with margin.
        let nyq = lambda / (4.0 * na);
        let os = ((pixel_nm / (0.95 * nyq)).ceil() as usize).max(1);

        // Ray bounds over the defocus range: position = −∂φ/∂k (φ in waves, k in cycles/nm).
        let (sx, sy) = params.aperture_shift;
        let nd = 9;
        let mut bb = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let nr = 64;
        for i in 0..=nr {
            for j in 0..=nr {
                let u = sx + 2.0 * (i as f64 / nr as f64) - 1.0;
                let v = sy + 2.0 * (j as f64 / nr as f64) - 1.0;
                if (u - sx).powi(2) + (v - sy).powi(2) > 1.0 {
                    continue;
                }
                let (_, du, dv) = params.base_phase(u, v);
                let kx = u * kna;
                let ky = v * kna;
                let kz = (kn * kn - kx * kx - ky * ky).sqrt();
                for t in 0..nd {
                    let d = defocus_min_nm
                        + (defocus_max_nm - defocus_min_nm) * t as f64 / (nd - 1) as f64;
                    let x = -du / kna + d * kx / kz;
                    let y = -dv / kna + d * ky / kz;
                    bb[0] = bb[0].min(x);
                    bb[1] = bb[1].max(x);
                    bb[2] = bb[2].min(y);
                    bb[3] = bb[3].max(y);
                }
            }
        }
        // Diffraction margin around the geometric bounds.
        let margin = 6.0 * lambda / na;
        let width = (bb[1] - bb[0]).max(bb[3] - bb[2]) + 2.0 * margin;
        let min_for_pupil = MIN_PUPIL_SAMPLES / (2.0 * kna * pixel_nm);
        let needed = ((width / pixel_nm).ceil() as usize)
            .max(min_domain_px)
            .max(min_for_pupil.ceil() as usize);
        let n = fast_size(needed);
        if n > MAX_DOMAIN_PX || n * os > 4 * MAX_DOMAIN_PX {
            return Err(PsfError::DomainTooLarge {
                needed: n,
                limit: MAX_DOMAIN_PX,
            });
        }
        let nf = n * os;
        let period = n as f64 * pixel_nm;
        let centre_nm = (0.5 * (bb[0] + bb[1]), 0.5 * (bb[2] + bb[3]));

        // Pupil samples on the k grid k = m/L, anti-aliased edge by 8×8 sub-cell coverage.
        let dk = 1.0 / period;
        let mut samples = Vec::new();
        let half = (nf / 2) as i64;
        let mmax = ((kna * (1.0 + (sx * sx + sy * sy).sqrt())) / dk).ceil() as i64 + 1;
        let cell_u = dk / kna;
        for my in -mmax..=mmax {
            for mx in -mmax..=mmax {
                if mx.abs() >= half || my.abs() >= half {
                    continue;
                }
                let u = mx as f64 * cell_u;
                let v = my as f64 * cell_u;
                let r = ((u - sx).powi(2) + (v - sy).powi(2)).sqrt();
                let amp = if r < 1.0 - cell_u {
                    1.0
                } else if r > 1.0 + cell_u {
                    0.0
                } else {
                    let ns = 8;
                    let mut hit = 0;
                    for a in 0..ns {
                        for b in 0..ns {
                            let uu = u + cell_u * ((a as f64 + 0.5) / ns as f64 - 0.5);
                            let vv = v + cell_u * ((b as f64 + 0.5) / ns as f64 - 0.5);
                            if (uu - sx).powi(2) + (vv - sy).powi(2) <= 1.0 {
                                hit += 1;
                            }
                        }
                    }
                    hit as f64 / (ns * ns) as f64
                };
                if amp <= 0.0 {
                    continue;
                }
                let kx = mx as f64 * dk;
                let ky = my as f64 * dk;
                let (phase, _, _) = params.base_phase(u, v);
                let kz = (kn * kn - kx * kx - ky * ky).max(0.0).sqrt() - kn;
                let ix = mx.rem_euclid(nf as i64) as usize;
                let iy = my.rem_euclid(nf as i64) as usize;
                samples.push(PupilSample {
                    index: iy * nf + ix,
                    amp,
                    phase,
                    kz,
                });
            }
        }
        let pupil_rows = samples
            .iter()
            .map(|p| {
                let r = p.index / nf;
                r.min(nf - r)
            })
            .max()
            .unwrap_or(0);
        let kz_max = samples.iter().map(|p| p.kz.abs()).fold(0.0, f64::max);
        let z_scale_nm = if kz_max > 0.0 {
            1.0 / (2.0 * PI * kz_max)
        } else {
            1.0
        };
        // Intensity band: |m| ≤ 2·NA/λ·L (+1 for safety), clipped to the fine grid.
        let band = ((2.0 * kna * period).ceil() as usize + 1).min(nf / 2 - 1);

        let mut planner = FftPlanner::new();
        let fft_f_inv = planner.plan_fft_inverse(nf);
        let fft_f_fwd = planner.plan_fft_forward(nf);
        let fft_d_inv = planner.plan_fft_inverse(n);
        let scratch_len = fft_f_inv
            .get_inplace_scratch_len()
            .max(fft_f_fwd.get_inplace_scratch_len())
            .max(fft_d_inv.get_inplace_scratch_len());
        Ok(Self {
            params: *params,
            pixel_nm,
            os,
            n,
            nf,
            period_nm: period,
            band,
            centre_nm,
            samples,
            pupil_rows,
            z_scale_nm,
            fft_f_inv,
            fft_f_fwd,
            fft_d_inv,
            scratch_len,
        })
    }

    /// The pupil parameters.
    pub fn params(&self) -> &PupilParams {
        &self.params
    }

    /// Pixel size (nm, object side).
    pub fn pixel_nm(&self) -> f64 {
        self.pixel_nm
    }

    /// Side of the periodic rendering domain (px).
    pub fn domain_px(&self) -> usize {
        self.n
    }

    /// Fine samples per pixel used for the field.
    pub fn oversampling(&self) -> usize {
        self.os
    }

    /// Number of pupil samples inside the aperture.
    pub fn pupil_samples(&self) -> usize {
        self.samples.len()
    }

    /// Offset (nm) from the emitter to the centre of the PSF's ray bounding box over the defocus range.
    pub fn centre_offset_nm(&self) -> (f64, f64) {
        self.centre_nm
    }

    /// Allocate the per-thread buffers.
    pub fn scratch(&self) -> PsfScratch {
        let nf2 = self.nf * self.nf;
        let n2 = self.n * self.n;
        PsfScratch {
            field: vec![Complex64::default(); nf2],
            field_z: vec![Complex64::default(); nf2],
            tmp: vec![Complex64::default(); nf2],
            aux: vec![Complex64::default(); nf2],
            dom: vec![Complex64::default(); n2],
            fft: vec![Complex64::default(); self.scratch_len],
            ramp_x: vec![Complex64::default(); 2 * self.band + 1],
            ramp_y: vec![Complex64::default(); 2 * self.band + 1],
            out: vec![0.0; n2],
            out_b: vec![0.0; n2],
        }
    }

    /// The pixel-integrated, unit-energy spectrum at `defocus_nm` (object side, emitter minus focal plane),
    /// optionally with its z derivative (for the Cramér–Rao bound).
    pub fn spectrum(&self, defocus_nm: f64, with_z: bool, s: &mut PsfScratch) -> PsfSpectrum {
        let nf = self.nf;
        let nf2 = nf * nf;
        let pupil = wrapped(self.pupil_rows, nf);
        let all = wrapped(nf, nf);
        // Only the pupil's rows are read by the first FFT pass.
        for r in &pupil {
            s.field[r.start * nf..r.end * nf].fill(Complex64::default());
            if with_z {
                s.field_z[r.start * nf..r.end * nf].fill(Complex64::default());
            }
        }
        for smp in &self.samples {
            let ph = 2.0 * PI * (smp.phase + smp.kz * defocus_nm);
            let e = Complex64::from_polar(smp.amp, ph);
            s.field[smp.index] = e;
            if with_z {
                s.field_z[smp.index] = e * Complex64::new(0.0, 2.0 * PI * smp.kz);
            }
        }
        // The field E and ∂E/∂d, transposed (index x·nf + y).
        let (field, tmp) = (&mut s.field[..nf2], &mut s.tmp[..nf2]);
        fft2_t(field, tmp, nf, &self.fft_f_inv, &pupil, &all, &mut s.fft);
        if with_z {
            let (fz, aux) = (&mut s.field_z[..nf2], &mut s.aux[..nf2]);
            fft2_t(fz, aux, nf, &self.fft_f_inv, &pupil, &all, &mut s.fft);
        }
        // I = |E|² and, in the same complex array, c·∂I/∂d = c·2·Re(E*·∂E/∂d) (c scales it to I's size).
        let c = self.z_scale_nm;
        if with_z {
            for ((z, e), ez) in s.field.iter_mut().zip(&s.tmp).zip(&s.aux) {
                *z = Complex64::new(e.norm_sqr(), c * 2.0 * (e.conj() * *ez).re);
            }
        } else {
            for (z, e) in s.field.iter_mut().zip(&s.tmp) {
                *z = Complex64::new(e.norm_sqr(), 0.0);
            }
        }
        // Its Fourier coefficients on the band's rows (index ky·nf + kx).
        let band_rows = wrapped(self.band, nf);
        let (field, tmp) = (&mut s.field[..nf2], &mut s.tmp[..nf2]);
        fft2_t_out(field, tmp, nf, &self.fft_f_fwd, &band_rows, &mut s.fft);
        // Two real arrays in one transform: Î(m) = (Z(m) + Z(−m)*)/2, ∂Î(m) = (Z(m) − Z(−m)*)/(2i·c).
        let at = |mx: i64, my: i64| {
            s.tmp[my.rem_euclid(nf as i64) as usize * nf + mx.rem_euclid(nf as i64) as usize]
        };
        // Fourier coefficients of the unit-energy PSF are Î_m/(Î_0·L²); pixel integration multiplies by
        // p²·sinc·sinc, and p²/L² = 1/N².
        let norm = 1.0 / (at(0, 0).re * (self.n * self.n) as f64);
        let b = self.band as i64;
        let w = 2 * self.band + 1;
        let p = self.pixel_nm;
        let sinc: Vec<f64> = (-b..=b)
            .map(|m| {
                let t = PI * p * m as f64 / self.period_nm;
                if t == 0.0 {
                    1.0
                } else {
                    t.sin() / t
                }
            })
            .collect();
        let mut g = vec![Complex64::default(); w * w];
        let mut gz = if with_z {
            Some(vec![Complex64::default(); w * w])
        } else {
            None
        };
        let half = Complex64::new(0.5, 0.0);
        let to_z = Complex64::new(0.0, -0.5 / c);
        for my in -b..=b {
            let sy = sinc[(my + b) as usize];
            for mx in -b..=b {
                let f = norm * sy * sinc[(mx + b) as usize];
                let k = ((my + b) as usize) * w + (mx + b) as usize;
                let zp = at(mx, my);
                let zm = at(-mx, -my).conj();
                g[k] = (zp + zm) * half * f;
                if let Some(gz) = gz.as_mut() {
                    gz[k] = (zp - zm) * to_z * f;
                }
            }
        }
        PsfSpectrum {
            defocus_nm,
            band: self.band,
            g,
            gz,
        }
    }

    /// Translation (nm) of the PSF at defocus `d_nm` relative to the PSF at `d_ref_nm`, from the peak of their
    /// cross-correlation (computed from the spectra; coarse search on a 40 nm grid within ±600 nm of `guess`,
    /// then parabola refinement). This is how the thesis measured the cubic PSF's shifts (§4.2).
    pub fn correlation_shift_nm(&self, d_nm: f64, d_ref_nm: f64, guess: (f64, f64)) -> (f64, f64) {
        let mut s = self.scratch();
        let a = self.spectrum(d_nm, false, &mut s);
        let r = self.spectrum(d_ref_nm, false, &mut s);
        self.correlation_shift_between(&a, &r, guess)
    }

    /// [`PsfModel::correlation_shift_nm`] for spectra made beforehand by this model: the translation (nm) of
    /// `a`'s PSF relative to `r`'s. `(NaN, NaN)` if the spectra come from models of different bands.
    pub fn correlation_shift_between(
        &self,
        a: &PsfSpectrum,
        r: &PsfSpectrum,
        guess: (f64, f64),
    ) -> (f64, f64) {
        if a.band != r.band || a.g.len() != r.g.len() {
            return (f64::NAN, f64::NAN);
        }
        let w = 2 * a.band + 1;
        let b = a.band as i64;
        let df = 1.0 / self.period_nm;
        let cross: Vec<Complex64> = a.g.iter().zip(&r.g).map(|(x, y)| x * y.conj()).collect();
        // corr(x, y) = Re Σ_my e^{2πi·df·my·y} Σ_mx cross[my, mx]·e^{2πi·df·mx·x}: separable, so a row of x
        // values costs one pass over the spectrum and each y then a sum over rows (or the same with the
        // roles of x and y exchanged).
        let ramp = |t: f64| -> Vec<Complex64> {
            (-b..=b)
                .map(|m| Complex64::from_polar(1.0, 2.0 * PI * df * m as f64 * t))
                .collect()
        };
        // Σ_mx cross[my, mx]·ex[mx] for every my.
        let rows_at = |ex: &[Complex64]| -> Vec<Complex64> {
            cross
                .chunks_exact(w)
                .map(|row| row.iter().zip(ex).map(|(c, e)| c * e).sum())
                .collect()
        };
        // Σ_my cross[my, mx]·ey[my] for every mx.
        let cols_at = |ey: &[Complex64]| -> Vec<Complex64> {
            let mut acc = vec![Complex64::default(); w];
            for (row, e) in cross.chunks_exact(w).zip(ey) {
                for (a, c) in acc.iter_mut().zip(row) {
                    *a += c * e;
                }
            }
            acc
        };
        let finish = |e: &[Complex64], inner: &[Complex64]| -> f64 {
            e.iter().zip(inner).map(|(e, v)| (e * v).re).sum()
        };
        let mut best = (guess.0, guess.1, f64::NEG_INFINITY);
        let step = 40.0;
        let ys: Vec<(f64, Vec<Complex64>)> = (-15..=15)
            .map(|j| {
                let y = guess.1 + j as f64 * step;
                (y, ramp(y))
            })
            .collect();
        for i in -15..=15 {
            let x = guess.0 + i as f64 * step;
            let inner = rows_at(&ramp(x));
            for (y, ey) in &ys {
                let c = finish(ey, &inner);
                if c > best.2 {
                    best = (x, *y, c);
                }
            }
        }
        let (mut x, mut y) = (best.0, best.1);
        // Parabola through three values along one axis, the other fixed: one pass over the spectrum each.
        let parabola = |inner: &[Complex64], t: f64, h: f64| -> f64 {
            let [cm, c0, cp] = [t - h, t, t + h].map(|u| finish(&ramp(u), inner));
            let den = cm - 2.0 * c0 + cp;
            if den < 0.0 {
                t + h * 0.5 * (cm - cp) / den
            } else {
                t
            }
        };
        for h in [10.0, 2.0] {
            for _ in 0..3 {
                x = parabola(&cols_at(&ramp(y)), x, h);
                y = parabola(&rows_at(&ramp(x)), y, h);
            }
        }
        (x, y)
    }

    /// Channel pixel `(col, row)` of the rendering domain's first pixel for an emitter at `(x_nm, y_nm)`.
    pub fn domain_origin(&self, x_nm: f64, y_nm: f64) -> (i64, i64) {
        let half = (self.n / 2) as f64;
        let c0 = ((x_nm + self.centre_nm.0) / self.pixel_nm - half).floor() as i64;
        let r0 = ((y_nm + self.centre_nm.1) / self.pixel_nm - half).floor() as i64;
        (c0, r0)
    }

    /// Render the PSF (or a derivative) `a` of an emitter at `(x_nm, y_nm)` (channel coordinates, nm) over the
    /// whole periodic domain into `s.out`, and optionally a second quantity `b` into `s.out_b` by the same
    /// complex FFT (both are real: `F⁻¹{A + i·c·B} = a + i·c·b`); returns the domain origin. Values are
    /// fractions of the emitter's photons per pixel.
    fn render_domain(
        &self,
        spec: &PsfSpectrum,
        x_nm: f64,
        y_nm: f64,
        a: Deriv,
        b: Option<Deriv>,
        s: &mut PsfScratch,
    ) -> (i64, i64) {
        let (c0, r0) = self.domain_origin(x_nm, y_nm);
        let p = self.pixel_nm;
        // Pixel (c, r) of the domain has its centre at x_e + c·p + δx.
        let dx = (c0 as f64 + 0.5) * p - x_nm;
        let dy = (r0 as f64 + 0.5) * p - y_nm;
        let band = spec.band as i64;
        let w = 2 * spec.band + 1;
        let df = 1.0 / self.period_nm;
        for m in -band..=band {
            let f = m as f64 * df;
            s.ramp_x[(m + band) as usize] = Complex64::from_polar(1.0, 2.0 * PI * f * dx);
            s.ramp_y[(m + band) as usize] = Complex64::from_polar(1.0, 2.0 * PI * f * dy);
        }
        let src = |d: Deriv| match d {
            Deriv::Z => spec.gz.as_deref().unwrap_or(&spec.g),
            _ => &spec.g,
        };
        // d/dx_e of exp(2πi f (x_c − x_e)) = −2πi f.
        let factor = |d: Deriv, mx: i64, my: i64| match d {
            Deriv::X => Complex64::new(0.0, -2.0 * PI * mx as f64 * df),
            Deriv::Y => Complex64::new(0.0, -2.0 * PI * my as f64 * df),
            Deriv::Value | Deriv::Z => Complex64::new(1.0, 0.0),
        };
        // The second quantity is scaled to the first's size in the shared transform (z derivatives are
        // ≈ 2π·max|Kz − n/λ| times smaller than the PSF).
        let size = |d: Deriv| {
            if d == Deriv::Z {
                1.0 / self.z_scale_nm
            } else {
                1.0
            }
        };
        let cb = b.map_or(1.0, |d| size(a) / size(d));
        let n = self.n;
        let rows = wrapped(spec.band, n);
        // The spectrum transposed (index kx·n + ky), only on the band's rows.
        for r in &rows {
            s.dom[r.start * n..r.end * n].fill(Complex64::default());
        }
        let (sa, sb) = (src(a), b.map(src));
        for my in -band..=band {
            let ry = s.ramp_y[(my + band) as usize];
            let iy = my.rem_euclid(n as i64) as usize;
            let k0 = (my + band) as usize * w;
            for mx in -band..=band {
                let k = k0 + (mx + band) as usize;
                let e = ry * s.ramp_x[(mx + band) as usize];
                let mut v = sa[k] * e * factor(a, mx, my);
                if let (Some(sb), Some(db)) = (sb, b) {
                    v += sb[k] * e * factor(db, mx, my) * Complex64::new(0.0, cb);
                }
                let ix = mx.rem_euclid(n as i64) as usize;
                s.dom[ix * n + iy] += v;
            }
        }
        let tmp = &mut s.tmp[..n * n];
        fft2_t(
            &mut s.dom,
            tmp,
            n,
            &self.fft_d_inv,
            &rows,
            &wrapped(n, n),
            &mut s.fft,
        );
        match b {
            Some(_) => {
                for ((o, ob), c) in s.out.iter_mut().zip(s.out_b.iter_mut()).zip(tmp.iter()) {
                    *o = c.re;
                    *ob = c.im / cb;
                }
            }
            None => {
                for (o, c) in s.out.iter_mut().zip(tmp.iter()) {
                    *o = c.re;
                }
            }
        }
        (c0, r0)
    }

    /// Render into a window `roi` of the channel's pixel grid (row-major `roi.width × roi.height` values written
    /// to `out`); pixels outside the PSF's domain get 0. Returns the sum of the written values for
    /// [`Deriv::Value`] (the fraction of the emitter's energy inside the window; 1 − truncated fraction).
    ///
    /// # Errors
    /// `out` of the wrong length.
    #[allow(clippy::too_many_arguments)]
    pub fn render_roi(
        &self,
        spec: &PsfSpectrum,
        x_nm: f64,
        y_nm: f64,
        roi: &Rect,
        deriv: Deriv,
        s: &mut PsfScratch,
        out: &mut [f64],
    ) -> Result<f64, PsfError> {
        let need = roi.width * roi.height;
        if out.len() != need {
            return Err(PsfError::BufferSize {
                expected: need,
                got: out.len(),
            });
        }
        out.iter_mut().for_each(|v| *v = 0.0);
        let origin = self.render_domain(spec, x_nm, y_nm, deriv, None, s);
        let mut total = 0.0;
        self.for_each_pixel(origin, roi, |i, k| {
            out[i] = s.out[k];
            total += s.out[k];
        });
        Ok(total)
    }

    /// [`PsfModel::render_roi`] of two quantities at once (e.g. the PSF and ∂/∂z, or ∂/∂x and ∂/∂y), by one
    /// FFT: `derivs[0]` into `out_a`, `derivs[1]` into `out_b`, equal to two calls of `render_roi` up to
    /// rounding.
    ///
    /// # Errors
    /// An output of the wrong length.
    #[allow(clippy::too_many_arguments)]
    pub fn render_roi_pair(
        &self,
        spec: &PsfSpectrum,
        x_nm: f64,
        y_nm: f64,
        roi: &Rect,
        derivs: [Deriv; 2],
        s: &mut PsfScratch,
        out_a: &mut [f64],
        out_b: &mut [f64],
    ) -> Result<(), PsfError> {
        let need = roi.width * roi.height;
        for got in [out_a.len(), out_b.len()] {
            if got != need {
                return Err(PsfError::BufferSize {
                    expected: need,
                    got,
                });
            }
        }
        out_a.fill(0.0);
        out_b.fill(0.0);
        let origin = self.render_domain(spec, x_nm, y_nm, derivs[0], Some(derivs[1]), s);
        self.for_each_pixel(origin, roi, |i, k| {
            out_a[i] = s.out[k];
            out_b[i] = s.out_b[k];
        });
        Ok(())
    }

    /// Add `photons ×` the PSF of an emitter at `(x_nm, y_nm)` into `image` (row-major, `roi.width ×
    /// roi.height`, whose first pixel is channel pixel `(roi.x, roi.y)`), clipped to the image.
    #[allow(clippy::too_many_arguments)]
    pub fn add_to_image(
        &self,
        spec: &PsfSpectrum,
        x_nm: f64,
        y_nm: f64,
        photons: f64,
        roi: &Rect,
        s: &mut PsfScratch,
        image: &mut [f64],
    ) -> Result<(), PsfError> {
        let need = roi.width * roi.height;
        if image.len() != need {
            return Err(PsfError::BufferSize {
                expected: need,
                got: image.len(),
            });
        }
        let origin = self.render_domain(spec, x_nm, y_nm, Deriv::Value, None, s);
        self.for_each_pixel(origin, roi, |i, k| {
            image[i] += photons * s.out[k];
        });
        Ok(())
    }

    /// Call `f(window index, domain index)` for every pixel of `roi` inside the domain whose first pixel is
    /// `(c0, r0)`.
    fn for_each_pixel(&self, (c0, r0): (i64, i64), roi: &Rect, mut f: impl FnMut(usize, usize)) {
        let n = self.n as i64;
        let (rx0, ry0) = (roi.x as i64, roi.y as i64);
        let (rw, rh) = (roi.width as i64, roi.height as i64);
        // Intersection of the domain [c0, c0+n) with the roi [rx0, rx0+rw).
        let cx_lo = c0.max(rx0);
        let cx_hi = (c0 + n).min(rx0 + rw);
        let cy_lo = r0.max(ry0);
        let cy_hi = (r0 + n).min(ry0 + rh);
        if cx_lo >= cx_hi || cy_lo >= cy_hi {
            return;
        }
        for cy in cy_lo..cy_hi {
            let dr = (cy - r0) as usize;
            let orow = (cy - ry0) as usize * roi.width;
            for cx in cx_lo..cx_hi {
                let dc = (cx - c0) as usize;
                f(orow + (cx - rx0) as usize, dr * self.n + dc);
            }
        }
    }
}

#[cfg(test)]
mod tests;
