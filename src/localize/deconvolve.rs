//! Wiener deconvolution of camera frames by a measured or simulated PSF (thesis Eq. 1.6, §2.7.2).
//!
//! In wavefront coding the cubic phase mask blurs every point into a large, asymmetric, nearly
//! defocus-invariant PSF. For point localisation each channel is deconvolved once with its in-focus PSF,
//! which turns the cubic PSF back into a compact, roughly Gaussian spot that ordinary detection
//! ([`crate::localize::detect`]) and Gaussian fitting can handle. The filter is the classic Wiener filter
//!
//! ```text
//! G(u, v) = H*(u, v) / (|H(u, v)|² + NSR),      recovered = IFFT( G · FFT(frame) )
//! ```
//!
//! with `H` the optical transfer function (DFT of the unit-sum PSF) and `NSR` a constant noise-to-signal
//! power ratio ("K factor"); the thesis found a constant NSR as good as a power law (§4.3) and tuned it by
//! hand. [`sparse_point_nsr`] and [`wiener_nsr_from_noise`] give a physically motivated starting value.
//!
//! # Plan once, apply many times
//! [`Wiener::new`] plans the FFTs (realfft row transforms, rustfft column transforms), computes the OTF
//! (in `f64`) and the filter for one frame size, one PSF and one NSR, and allocates every buffer.
//! [`Wiener::apply_into`] then deconvolves any number of frames of that size without allocating.
//!
//! # Geometry and the PSF origin
//! Frames and PSFs are `rows = y, cols = x`. Sub-pixel positions use the crate convention that the centre
//! of pixel `(r, c)` is at `(r + 0.5, c + 0.5)` px. The `origin = (row, col)` passed to [`Wiener::new`] is
//! the position, in that convention and in PSF-array pixels, that corresponds to *zero shift*: a point
//! source at position `p` in the object produces a PSF copy whose array position `origin` lands on `p`.
//! For a PSF whose peak sits in the centre of pixel `(12, 12)` and that peak should define the position,
//! pass `origin = (12.5, 12.5)`; [`geometric_centre`] and [`psf_centroid`] compute the two common choices.
//! A fractional origin is applied exactly as a linear phase ramp on the OTF (at the Nyquist frequency of an
//! even transform length the ramp is replaced by its real part `cos(π f)` so that the filter stays
//! Hermitian and the output real).
//!
//! # Boundary handling
//! A circular FFT would wrap the tens-of-pixel PSF tails of spots near one border onto the opposite
//! border, and the step between opposite borders would ring through the whole frame. So the frame is
//! embedded in a larger periodic canvas of a fast FFT size (only prime factors 2, 3, 5, 7; even) at least
//! `frame + PSF extent` (and at least [`MIN_PAD_PX`] more) in each axis, the padding is filled, and the
//! result is cropped back. The fill: each padding pixel starts at the value of the nearest frame edge
//! pixel and is blended by a raised cosine of length [`WienerOptions::taper_px`] (default 3 px) to the
//! frame's *robust border background* (median of the outermost ring of pixels); the same happens from
//! the opposite edge across the periodic wrap, and the padding rows blend the extended first and last
//! rows, so the canvas is continuous everywhere, corners included.
//!
//! Why a short replicate-and-taper fill (choice measured on an α = 3 cubic PSF, a Gaussian and the
//! L-tailed test kernel, at NSR 10⁻⁴ and 10⁻², spots on all edges and corners):
//! * a constant background fill (no taper) leaves a step at the border that rings: its largest artefact
//!   was 1.4–1.8× that of the 3-px taper and border-spot fluxes were off by up to 100 % at low NSR;
//! * long tapers (edge replication over the PSF extent or over half the padding) and mirroring over
//!   6–12 px invent bright streaks outside the frame; the inverse of a cubic PSF is very non-local, so
//!   the phantom sources they imply leak back and removed 30–60 % of the flux of spots near the edge;
//! * mirroring over 3 px performed like the 3-px replicate taper, so the simpler one was kept;
//! * the border median is robust to a few bright spots on the edge and is the level the unseen
//!   surroundings most plausibly have in sparse fluorescence data.
//!
//! Light of in-frame spots that left the frame is lost and cannot be restored by any fill, but it can be
//! *predicted*: with [`WienerOptions::boundary_refinements`] > 0 the spots recovered inside the frame are
//! re-convolved with the PSF, their predicted light beyond the border is used as the fill (plus the
//! edge residual tapered as above) and the frame is deconvolved again. Each pass costs two extra 2D FFT
//! pairs; at NSR 10⁻⁴ one pass halved the worst border artefact and cut border-spot flux errors from
//! ~35 % to ~11 %; at NSR 10⁻² it made little difference, hence off by default.
//!
//! # Units
//! Intensities are unit-agnostic (photoelectrons in the pipeline); the PSF is normalised to unit sum
//! internally, so `G(0) = 1 / (1 + NSR)` and the total flux of a spot is preserved up to that factor.

use ndarray::{Array2, ArrayView2, ArrayViewMut2};
use realfft::num_complex::Complex;
use realfft::{ComplexToReal, FftNum, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// Largest accepted PSF array side (px).
pub const MAX_PSF_DIM: usize = 1024;
/// Largest accepted frame side (px).
pub const MAX_FRAME_DIM: usize = 16384;
/// Largest accepted number of pixels of the padded FFT canvas.
pub const MAX_PADDED_PIXELS: usize = 1 << 26;
/// Minimum padding added to each frame axis (px), even for a tiny PSF, so the taper is never abrupt.
pub const MIN_PAD_PX: usize = 16;

/// Errors from planning or applying a Wiener deconvolution.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeconvError {
    /// The frame size is zero or larger than the supported limits.
    #[error(
        "invalid frame size {height}×{width} px (must be 1..={max} per side and fit the FFT limit)"
    )]
    InvalidFrameSize {
        /// Requested number of rows (px).
        height: usize,
        /// Requested number of columns (px).
        width: usize,
        /// Largest accepted side (px).
        max: usize,
    },
    /// The PSF array is empty or larger than [`MAX_PSF_DIM`].
    #[error("invalid PSF size {height}×{width} px (must be 1..={max} per side)")]
    InvalidPsfSize {
        /// PSF rows (px).
        height: usize,
        /// PSF columns (px).
        width: usize,
        /// Largest accepted side (px).
        max: usize,
    },
    /// The PSF contains a NaN or infinite value.
    #[error("PSF contains a non-finite value at row {row}, col {col}")]
    NonFinitePsf {
        /// Row of the offending PSF pixel.
        row: usize,
        /// Column of the offending PSF pixel.
        col: usize,
    },
    /// The PSF does not sum to a positive finite number, so it cannot be normalised.
    #[error("PSF sum {0} is not positive and finite")]
    PsfSumNotPositive(f64),
    /// The origin is not finite or lies outside the PSF array.
    #[error(
        "PSF origin ({row}, {col}) px must be finite and inside the {height}×{width} PSF array"
    )]
    InvalidOrigin {
        /// Requested origin row (px, centre-of-first-pixel = 0.5).
        row: f64,
        /// Requested origin column (px, centre-of-first-pixel = 0.5).
        col: f64,
        /// PSF rows (px).
        height: usize,
        /// PSF columns (px).
        width: usize,
    },
    /// The noise-to-signal ratio is negative or not finite.
    #[error("noise-to-signal ratio {0} must be finite and ≥ 0")]
    InvalidNsr(f64),
    /// A helper parameter is out of range (name and value given).
    #[error("invalid parameter {name} = {value}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Offending value.
        value: f64,
    },
    /// Input or output array shape differs from the planned frame shape.
    #[error(
        "shape mismatch: planned {expected:?}, input {input:?}, output {output:?} (rows, cols)"
    )]
    ShapeMismatch {
        /// Planned (rows, cols).
        expected: (usize, usize),
        /// Input (rows, cols).
        input: (usize, usize),
        /// Output (rows, cols).
        output: (usize, usize),
    },
    /// The input frame contains a NaN or infinite pixel (it would spread over the whole result).
    #[error("input frame contains a non-finite pixel at row {row}, col {col}")]
    NonFiniteInput {
        /// Row of the first offending pixel.
        row: usize,
        /// Column of the first offending pixel.
        col: usize,
    },
    /// The FFT library rejected a buffer (an internal error; should not happen).
    #[error("FFT failed: {0}")]
    Fft(String),
}

/// Noise-to-signal power ratio `NSR = noise power spectrum / object power spectrum` for white noise.
///
/// `noise_var`: per-pixel noise variance (e.g. e⁻², `background + read_noise²` for a Poisson background);
/// `signal_power_per_freq`: expected object power spectral density in the same per-pixel normalisation,
/// i.e. `E|F(u)|² / N_pixels` (e⁻²). Both must be finite; `noise_var ≥ 0`, `signal_power_per_freq > 0`.
///
/// # Errors
/// [`DeconvError::InvalidParameter`] for a negative, zero (signal) or non-finite argument.
pub fn wiener_nsr_from_noise(
    noise_var: f64,
    signal_power_per_freq: f64,
) -> Result<f64, DeconvError> {
    if !(noise_var.is_finite() && noise_var >= 0.0) {
        return Err(DeconvError::InvalidParameter {
            name: "noise_var",
            value: noise_var,
        });
    }
    if !(signal_power_per_freq.is_finite() && signal_power_per_freq > 0.0) {
        return Err(DeconvError::InvalidParameter {
            name: "signal_power_per_freq",
            value: signal_power_per_freq,
        });
    }
    Ok(noise_var / signal_power_per_freq)
}

/// NSR for a sparse scene of point emitters: `σ² / (ρ · A²)` (dimensionless).
///
/// A scene of emitters of `photons_per_emitter = A` e⁻ at random positions with density
/// `emitters_per_px = ρ` has a flat object power spectrum `E|F(u)|²/N = ρ·A²`; white noise of per-pixel
/// variance `noise_var_per_px = σ²` (e⁻², ≈ background + read noise² + mean signal per pixel) has a flat
/// noise spectrum `σ²` in the same normalisation. The ratio is the Wiener-optimal constant NSR; in
/// practice it is a starting point to be tuned (the thesis tuned it by eye).
///
/// # Errors
/// [`DeconvError::InvalidParameter`] if an argument is non-finite, `noise_var_per_px < 0`, or the photon
/// count or density is not positive.
pub fn sparse_point_nsr(
    noise_var_per_px: f64,
    photons_per_emitter: f64,
    emitters_per_px: f64,
) -> Result<f64, DeconvError> {
    if !(photons_per_emitter.is_finite() && photons_per_emitter > 0.0) {
        return Err(DeconvError::InvalidParameter {
            name: "photons_per_emitter",
            value: photons_per_emitter,
        });
    }
    if !(emitters_per_px.is_finite() && emitters_per_px > 0.0) {
        return Err(DeconvError::InvalidParameter {
            name: "emitters_per_px",
            value: emitters_per_px,
        });
    }
    wiener_nsr_from_noise(
        noise_var_per_px,
        emitters_per_px * photons_per_emitter * photons_per_emitter,
    )
}

/// Centre of the PSF array, `(rows/2, cols/2)` px (centre-of-first-pixel = 0.5 convention).
///
/// For an odd-sized array this is the centre of the middle pixel.
pub fn geometric_centre(psf: ArrayView2<f32>) -> (f64, f64) {
    let (h, w) = psf.dim();
    (h as f64 / 2.0, w as f64 / 2.0)
}

/// Intensity centroid `(row, col)` of the PSF in px (centre-of-first-pixel = 0.5), or `None` if the PSF
/// has a non-finite value or a non-positive sum.
pub fn psf_centroid(psf: ArrayView2<f32>) -> Option<(f64, f64)> {
    let (mut s, mut sr, mut sc) = (0.0f64, 0.0f64, 0.0f64);
    for ((r, c), &v) in psf.indexed_iter() {
        if !v.is_finite() {
            return None;
        }
        let v = f64::from(v);
        s += v;
        sr += v * (r as f64 + 0.5);
        sc += v * (c as f64 + 0.5);
    }
    (s > 0.0 && s.is_finite()).then(|| (sr / s, sc / s))
}

/// Smallest even number `≥ n` whose only prime factors are 2, 3, 5 and 7 (a fast FFT length).
pub fn fast_fft_len(n: usize) -> usize {
    let mut m = n.max(2);
    loop {
        if m.is_multiple_of(2) {
            let mut k = m;
            for p in [2, 3, 5, 7] {
                while k.is_multiple_of(p) {
                    k /= p;
                }
            }
            if k == 1 {
                return m;
            }
        }
        m += 1;
    }
}

fn fft_err(e: realfft::FftError) -> DeconvError {
    DeconvError::Fft(e.to_string())
}

/// Shared 2D real FFT plans of an `hp × wp` canvas (`wp` even). The half spectrum (`wc = wp/2 + 1` columns)
/// is stored transposed (`spec[k * hp + r]`, column `k` contiguous) so the column transforms run in one batch
/// call. Buffers are separate ([`Fft2Buf`]) so that one plan serves several workers.
pub(crate) struct Fft2Plans<T: FftNum> {
    /// Canvas rows.
    pub(crate) hp: usize,
    /// Canvas columns.
    pub(crate) wp: usize,
    r2c: Arc<dyn RealToComplex<T>>,
    c2r: Arc<dyn ComplexToReal<T>>,
    col_fwd: Arc<dyn Fft<T>>,
    col_inv: Arc<dyn Fft<T>>,
}

/// Per-worker buffers of an [`Fft2Plans`]; `spec` holds the transposed half spectrum.
pub(crate) struct Fft2Buf<T: FftNum> {
    row_real: Vec<T>,
    row_spec: Vec<Complex<T>>,
    row_scratch: Vec<Complex<T>>,
    col_scratch: Vec<Complex<T>>,
    /// Transposed half spectrum, `spec[k * hp + r]`.
    pub(crate) spec: Vec<Complex<T>>,
}

impl<T: FftNum> Fft2Plans<T> {
    /// Plans transforms for an `hp × wp` canvas; `wp` must be even.
    pub(crate) fn new(hp: usize, wp: usize) -> Self {
        let mut rp = RealFftPlanner::<T>::new();
        let mut cp = FftPlanner::<T>::new();
        Self {
            hp,
            wp,
            r2c: rp.plan_fft_forward(wp),
            c2r: rp.plan_fft_inverse(wp),
            col_fwd: cp.plan_fft_forward(hp),
            col_inv: cp.plan_fft_inverse(hp),
        }
    }

    /// Columns of the half spectrum.
    pub(crate) fn wc(&self) -> usize {
        self.wp / 2 + 1
    }

    /// Buffers for one worker.
    pub(crate) fn buffers(&self) -> Fft2Buf<T> {
        let z = Complex::new(T::zero(), T::zero());
        Fft2Buf {
            row_real: vec![T::zero(); self.wp],
            row_spec: vec![z; self.wc()],
            row_scratch: vec![z; self.r2c.get_scratch_len().max(self.c2r.get_scratch_len())],
            col_scratch: vec![
                z;
                self.col_fwd
                    .get_inplace_scratch_len()
                    .max(self.col_inv.get_inplace_scratch_len())
            ],
            spec: vec![z; self.wc() * self.hp],
        }
    }

    /// Forward transform of the canvas whose row `r` is written by `fill(r, row)` into `b.spec`.
    pub(crate) fn forward(
        &self,
        b: &mut Fft2Buf<T>,
        mut fill: impl FnMut(usize, &mut [T]),
    ) -> Result<(), realfft::FftError> {
        let hp = self.hp;
        for r in 0..hp {
            fill(r, &mut b.row_real);
            self.r2c
                .process_with_scratch(&mut b.row_real, &mut b.row_spec, &mut b.row_scratch)?;
            for (k, &v) in b.row_spec.iter().enumerate() {
                b.spec[k * hp + r] = v;
            }
        }
        self.col_fwd
            .process_with_scratch(&mut b.spec, &mut b.col_scratch);
        Ok(())
    }

    /// Unnormalised inverse transform of `b.spec` (destroyed); rows `0..rows` are handed to `sink(r, row)`.
    pub(crate) fn inverse(
        &self,
        b: &mut Fft2Buf<T>,
        rows: usize,
        mut sink: impl FnMut(usize, &[T]),
    ) -> Result<(), realfft::FftError> {
        let hp = self.hp;
        self.col_inv
            .process_with_scratch(&mut b.spec, &mut b.col_scratch);
        for r in 0..rows.min(hp) {
            for (k, v) in b.row_spec.iter_mut().enumerate() {
                *v = b.spec[k * hp + r];
            }
            // Hermitian symmetry makes these exactly real; clear the rounding residue realfft rejects.
            b.row_spec[0].im = T::zero();
            if let Some(last) = b.row_spec.last_mut() {
                last.im = T::zero();
            }
            self.c2r
                .process_with_scratch(&mut b.row_spec, &mut b.row_real, &mut b.row_scratch)?;
            sink(r, &b.row_real);
        }
        Ok(())
    }
}

/// One planned 2D real FFT with its own buffers (a Wiener plan is used by one thread at a time).
struct Fft2<T: FftNum> {
    plans: Fft2Plans<T>,
    buf: Fft2Buf<T>,
}

impl<T: FftNum> Fft2<T> {
    /// Plans transforms for an `hp × wp` canvas; `wp` must be even.
    fn new(hp: usize, wp: usize) -> Self {
        let plans = Fft2Plans::new(hp, wp);
        let buf = plans.buffers();
        Self { plans, buf }
    }

    /// See [`Fft2Plans::forward`].
    fn forward(&mut self, fill: impl FnMut(usize, &mut [T])) -> Result<(), DeconvError> {
        self.plans.forward(&mut self.buf, fill).map_err(fft_err)
    }

    /// See [`Fft2Plans::inverse`].
    fn inverse(&mut self, rows: usize, sink: impl FnMut(usize, &[T])) -> Result<(), DeconvError> {
        self.plans
            .inverse(&mut self.buf, rows, sink)
            .map_err(fft_err)
    }
}

/// Boundary-handling options of a [`Wiener`] plan (see the module docs); `Default` is the recommended set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WienerOptions {
    /// Length (px) of the raised-cosine taper that blends each frame edge into the background fill;
    /// values ≤ 1 give a constant background fill. Default 3.
    pub taper_px: f64,
    /// Boundary refinement passes (0–8): re-fill the padding with the PSF tails predicted from the spots
    /// recovered inside the frame and deconvolve again. Each pass costs two more 2D FFT pairs; worth it
    /// at low NSR (high-SNR bead data). Default 0.
    pub boundary_refinements: usize,
}

impl Default for WienerOptions {
    fn default() -> Self {
        WienerOptions {
            taper_px: 3.0,
            boundary_refinements: 0,
        }
    }
}

/// Largest accepted [`WienerOptions::boundary_refinements`].
pub const MAX_BOUNDARY_REFINEMENTS: usize = 8;

/// Raised-cosine weights for one periodic padding gap of `gap` px between the end of the frame and the
/// (wrapped) start. `end[j]` weights the last frame value at distance `j` px past the end, `start[j]`
/// the first frame value at distance `j` px before the start; both are 1 at `j = 0`, fall to 0 at their
/// length and never overlap (the lengths are scaled down if they would not fit in the gap).
#[derive(Debug, Clone)]
struct Taper {
    end: Vec<f32>,
    start: Vec<f32>,
}

impl Taper {
    fn new(gap: usize, len_end: f64, len_start: f64) -> Self {
        let (mut le, mut ls) = (len_end.max(1.0), len_start.max(1.0));
        let room = (gap + 1) as f64;
        if le + ls > room {
            let k = room / (le + ls);
            le *= k;
            ls *= k;
        }
        let weights = |len: f64| -> Vec<f32> {
            (0..=gap)
                .map(|j| {
                    let t = j as f64 / len;
                    if t < 1.0 {
                        (0.5 * (1.0 + (std::f64::consts::PI * t).cos())) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        Taper {
            end: weights(le),
            start: weights(ls),
        }
    }

    /// Weights `(end, start)` for the `j`-th gap pixel, `j = 1..=gap` counted from the frame end.
    fn at(&self, j: usize) -> (f32, f32) {
        let gap = self.end.len() - 1;
        (self.end[j], self.start[gap + 1 - j])
    }
}

/// A Wiener deconvolution planned for one frame size, PSF and NSR; reusable across frames.
pub struct Wiener {
    height: usize,
    width: usize,
    nsr: f64,
    noise_gain: f64,
    fft: Fft2<f32>,
    /// Filter `G / (hp·wp)` in the transposed half-spectrum layout of [`Fft2`].
    filter: Vec<Complex<f32>>,
    otf: Array2<Complex<f64>>,
    taper_w: Taper,
    taper_h: Taper,
    ext_top: Vec<f32>,
    ext_bottom: Vec<f32>,
    ring: Vec<f32>,
    /// Number of boundary refinement passes (each costs two more 2D FFT pairs).
    refine_passes: usize,
    /// `G(0)`: how a constant level is scaled by the filter.
    dc_gain: f64,
    /// Canvas-sized scratch for the boundary prediction (`hp × wp`, row-major).
    canvas: Vec<f32>,
    /// Reconvolution filter `H / (hp·wp)` in the transposed half-spectrum layout.
    reconv: Vec<Complex<f32>>,
}

impl std::fmt::Debug for Wiener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Wiener")
            .field("height", &self.height)
            .field("width", &self.width)
            .field("padded", &self.padded_shape())
            .field("nsr", &self.nsr)
            .finish_non_exhaustive()
    }
}

impl Wiener {
    /// Plans the deconvolution of `height × width` px frames by `psf` with constant `nsr` (≥ 0).
    ///
    /// `psf`: rows = y, cols = x, any non-negative-sum array up to [`MAX_PSF_DIM`] per side (normalised
    /// to unit sum here). `origin`: (row, col) px position inside the PSF array that maps to zero shift,
    /// centre-of-first-pixel = 0.5, in `[0, rows] × [0, cols]`; fractions are applied as a phase ramp.
    /// `nsr = 0` gives the inverse filter, with `G = 0` where `H = 0`.
    ///
    /// # Errors
    /// Invalid sizes, a non-finite PSF value, a PSF sum ≤ 0, an origin outside the array or a bad NSR.
    pub fn new(
        height: usize,
        width: usize,
        psf: ArrayView2<f32>,
        origin: (f64, f64),
        nsr: f64,
    ) -> Result<Wiener, DeconvError> {
        Self::with_options(height, width, psf, origin, nsr, &WienerOptions::default())
    }

    /// As [`Wiener::new`] with explicit boundary-handling options.
    ///
    /// # Errors
    /// As [`Wiener::new`], plus [`DeconvError::InvalidParameter`] for a non-finite or negative
    /// `taper_px` or more than [`MAX_BOUNDARY_REFINEMENTS`] refinements.
    pub fn with_options(
        height: usize,
        width: usize,
        psf: ArrayView2<f32>,
        origin: (f64, f64),
        nsr: f64,
        options: &WienerOptions,
    ) -> Result<Wiener, DeconvError> {
        if !(options.taper_px.is_finite() && options.taper_px >= 0.0) {
            return Err(DeconvError::InvalidParameter {
                name: "taper_px",
                value: options.taper_px,
            });
        }
        let refine = options.boundary_refinements;
        if refine > MAX_BOUNDARY_REFINEMENTS {
            return Err(DeconvError::InvalidParameter {
                name: "boundary_refinements",
                value: refine as f64,
            });
        }
        let (ph, pw) = psf.dim();
        if ph == 0 || pw == 0 || ph > MAX_PSF_DIM || pw > MAX_PSF_DIM {
            return Err(DeconvError::InvalidPsfSize {
                height: ph,
                width: pw,
                max: MAX_PSF_DIM,
            });
        }
        let bad_frame = DeconvError::InvalidFrameSize {
            height,
            width,
            max: MAX_FRAME_DIM,
        };
        if height == 0 || width == 0 || height > MAX_FRAME_DIM || width > MAX_FRAME_DIM {
            return Err(bad_frame);
        }
        if !(nsr.is_finite() && nsr >= 0.0) {
            return Err(DeconvError::InvalidNsr(nsr));
        }
        let (or, oc) = origin;
        // `contains` is false for NaN, so this also rejects non-finite origins.
        if !((0.0..=ph as f64).contains(&or) && (0.0..=pw as f64).contains(&oc)) {
            return Err(DeconvError::InvalidOrigin {
                row: or,
                col: oc,
                height: ph,
                width: pw,
            });
        }
        let mut sum = 0.0f64;
        for ((r, c), &v) in psf.indexed_iter() {
            if !v.is_finite() {
                return Err(DeconvError::NonFinitePsf { row: r, col: c });
            }
            sum += f64::from(v);
        }
        if !(sum.is_finite() && sum > 0.0) {
            return Err(DeconvError::PsfSumNotPositive(sum));
        }

        let hp = fast_fft_len(height + ph.max(MIN_PAD_PX));
        let wp = fast_fft_len(width + pw.max(MIN_PAD_PX));
        if hp.saturating_mul(wp) > MAX_PADDED_PIXELS {
            return Err(bad_frame);
        }
        let wc = wp / 2 + 1;

        // Integer part of the origin → circular placement; fractional part → phase ramp.
        // PSF pixel i sits at shift s = i + 0.5 − origin = (i − n) − f with n = round(origin − 0.5).
        let (dr, dc) = (or - 0.5, oc - 0.5);
        let (nr, nc) = (dr.round(), dc.round());
        let (fr, fc) = (dr - nr, dc - nc);
        let (nr, nc) = (nr as i64, nc as i64);
        let mut canvas = Array2::<f64>::zeros((hp, wp));
        for ((i, j), &v) in psf.indexed_iter() {
            let m = (i as i64 - nr).rem_euclid(hp as i64) as usize;
            let k = (j as i64 - nc).rem_euclid(wp as i64) as usize;
            canvas[[m, k]] += f64::from(v) / sum;
        }
        let mut f64fft = Fft2::<f64>::new(hp, wp);
        f64fft.forward(|r, row| {
            for (d, s) in row.iter_mut().zip(canvas.row(r)) {
                *d = *s;
            }
        })?;
        // Phase ramp e^{+2πi u f / N} with signed frequency u; real cos(π f) at an even Nyquist bin.
        let ramp = |u: usize, n: usize, f: f64| -> Complex<f64> {
            if n.is_multiple_of(2) && u == n / 2 {
                Complex::new((std::f64::consts::PI * f).cos(), 0.0)
            } else {
                let us = if u > n / 2 {
                    u as f64 - n as f64
                } else {
                    u as f64
                };
                Complex::from_polar(1.0, 2.0 * std::f64::consts::PI * us * f / n as f64)
            }
        };
        let ramp_r: Vec<Complex<f64>> = (0..hp).map(|u| ramp(u, hp, fr)).collect();
        let ramp_c: Vec<Complex<f64>> = (0..wc).map(|u| ramp(u, wp, fc)).collect();

        let scale = 1.0 / (hp as f64 * wp as f64);
        let mut otf = Array2::<Complex<f64>>::zeros((hp, wc));
        let mut filter = vec![Complex::new(0.0f32, 0.0); wc * hp];
        let mut reconv = vec![Complex::new(0.0f32, 0.0); wc * hp];
        let mut dc_gain = 0.0;
        let mut gain_sum = 0.0f64;
        for k in 0..wc {
            // Columns 0 and wp/2 appear once in the full spectrum, the others twice (conjugate pair).
            let mult = if k == 0 || k == wp / 2 { 1.0 } else { 2.0 };
            for r in 0..hp {
                let h = f64fft.buf.spec[k * hp + r] * ramp_r[r] * ramp_c[k];
                otf[[r, k]] = h;
                let den = h.norm_sqr() + nsr;
                let g = if den > 0.0 {
                    h.conj() / den
                } else {
                    Complex::new(0.0, 0.0)
                };
                gain_sum += mult * g.norm_sqr();
                if r == 0 && k == 0 {
                    dc_gain = g.re;
                }
                let hs = h * scale;
                reconv[k * hp + r] = Complex::new(hs.re as f32, hs.im as f32);
                let gs = g * scale;
                filter[k * hp + r] = Complex::new(gs.re as f32, gs.im as f32);
            }
        }

        let mut ring = Vec::with_capacity(2 * (height + width));
        ring.resize(2 * (height + width), 0.0);
        Ok(Wiener {
            height,
            width,
            nsr,
            noise_gain: gain_sum * scale,
            fft: Fft2::new(hp, wp),
            filter,
            otf,
            taper_w: Taper::new(wp - width, options.taper_px, options.taper_px),
            taper_h: Taper::new(hp - height, options.taper_px, options.taper_px),
            ext_top: vec![0.0; wp],
            ext_bottom: vec![0.0; wp],
            ring,
            refine_passes: refine,
            dc_gain,
            canvas: vec![0.0; if refine > 0 { hp * wp } else { 0 }],
            reconv,
        })
    }

    /// The constant noise-to-signal ratio of the filter (dimensionless).
    pub fn nsr(&self) -> f64 {
        self.nsr
    }

    /// Planned frame shape `(rows, cols)` in px.
    pub fn shape(&self) -> (usize, usize) {
        (self.height, self.width)
    }

    /// Padded FFT canvas shape `(rows, cols)` in px.
    pub fn padded_shape(&self) -> (usize, usize) {
        (self.fft.plans.hp, self.fft.plans.wp)
    }

    /// OTF of the unit-sum PSF including the origin phase ramp, as the half spectrum of the padded canvas:
    /// shape `(padded rows, padded cols / 2 + 1)`, element `[v, u]` at frequency `(v/rows_p, u/cols_p)`
    /// cycles/px (rows `v > rows_p/2` are negative frequencies); `H(0, 0) = 1`.
    pub fn otf(&self) -> ArrayView2<'_, Complex<f64>> {
        self.otf.view()
    }

    /// Output/input variance ratio for white input noise, `mean_u |G(u)|²` (dimensionless); use it to
    /// predict the noise level of a deconvolved frame (boundary effects aside).
    pub fn noise_gain(&self) -> f64 {
        self.noise_gain
    }

    /// Deconvolves one frame (rows = y, cols = x, same shape as planned) into `out`; never allocates.
    ///
    /// # Errors
    /// [`DeconvError::ShapeMismatch`] if `input` or `out` is not the planned shape;
    /// [`DeconvError::NonFiniteInput`] if a pixel is NaN or infinite (`out` is then left unspecified).
    pub fn apply_into(
        &mut self,
        input: ArrayView2<f32>,
        mut out: ArrayViewMut2<f32>,
    ) -> Result<(), DeconvError> {
        let (h, w) = (self.height, self.width);
        if input.dim() != (h, w) || out.dim() != (h, w) {
            return Err(DeconvError::ShapeMismatch {
                expected: (h, w),
                input: input.dim(),
                output: out.dim(),
            });
        }
        // A branch-free scan first (it vectorises); the position only when something is not finite.
        let all_finite = match input.as_slice() {
            Some(sl) => sl.iter().fold(true, |a, v| a & v.is_finite()),
            None => input.iter().all(|v| v.is_finite()),
        };
        if !all_finite {
            for ((r, c), v) in input.indexed_iter() {
                if !v.is_finite() {
                    return Err(DeconvError::NonFiniteInput { row: r, col: c });
                }
            }
        }

        // Robust fill level: median of the outermost ring of frame pixels.
        let ring = &mut self.ring;
        let mut n = 0;
        for c in 0..w {
            ring[n] = input[[0, c]];
            ring[n + 1] = input[[h - 1, c]];
            n += 2;
        }
        for r in 0..h {
            ring[n] = input[[r, 0]];
            ring[n + 1] = input[[r, w - 1]];
            n += 2;
        }
        let ring = &mut ring[..n];
        let mid = n / 2;
        let (_, &mut bg, _) = ring.select_nth_unstable_by(mid, f32::total_cmp);

        let (hp, wp) = (self.fft.plans.hp, self.fft.plans.wp);
        let bg_out = (f64::from(bg) * self.dc_gain) as f32;
        for pass in 0..=self.refine_passes {
            let have_q = pass > 0;
            if have_q {
                // Prediction of the canvas from the sources recovered inside the frame only: the
                // tails that in-frame spots send across the border, to fill the padding with.
                let canvas = &mut self.canvas;
                canvas.fill(0.0);
                self.fft.inverse(h, |r, row| {
                    for (d, s) in canvas[r * wp..r * wp + w].iter_mut().zip(row) {
                        *d = *s - bg_out;
                    }
                })?;
                self.fft
                    .forward(|r, buf| buf.copy_from_slice(&canvas[r * wp..(r + 1) * wp]))?;
                for (s, g) in self.fft.buf.spec.iter_mut().zip(&self.reconv) {
                    *s *= *g;
                }
                self.fft.inverse(hp, |r, row| {
                    canvas[r * wp..(r + 1) * wp].copy_from_slice(row);
                })?;
            }
            let q = &self.canvas;
            let qrow = |r: usize, c: usize| if have_q { q[r * wp + c] } else { 0.0 };
            let taper_w = &self.taper_w;
            let taper_h = &self.taper_h;
            // Frame row r extended across the column gap: bg + prediction + edge residual · taper. (Slices
            // and the prediction-free case as separate loops: these fills were a fifth of a filter's work
            // through the element-wise closures; the values are the same.)
            let gap = wp - w;
            let extend = |r: usize, buf: &mut [f32]| {
                let row = input.row(r);
                match row.as_slice() {
                    Some(src) => buf[..w].copy_from_slice(src),
                    None => {
                        for (d, s) in buf.iter_mut().zip(row) {
                            *d = *s;
                        }
                    }
                }
                let e_last = buf[w - 1] - bg - qrow(r, w - 1);
                let e_first = buf[0] - bg - qrow(r, 0);
                let (ends, starts) = (&taper_w.end[1..=gap], &taper_w.start[1..=gap]);
                let tail = &mut buf[w..w + gap];
                if have_q {
                    let qr = &q[r * wp + w..r * wp + wp];
                    for (j, d) in tail.iter_mut().enumerate() {
                        // `Taper::at(j + 1)`: the end weight j + 1 and the start weight gap − j.
                        *d = bg + qr[j] + e_last * ends[j] + e_first * starts[gap - 1 - j];
                    }
                } else {
                    for ((d, &a), &b) in tail.iter_mut().zip(ends).zip(starts.iter().rev()) {
                        *d = bg + 0.0 + e_last * a + e_first * b;
                    }
                }
            };
            extend(0, &mut self.ext_top);
            extend(h - 1, &mut self.ext_bottom);
            for c in 0..wp {
                self.ext_top[c] -= bg + qrow(0, c);
                self.ext_bottom[c] -= bg + qrow(h - 1, c);
            }
            let (top, bottom) = (&self.ext_top, &self.ext_bottom);
            self.fft.forward(|r, buf| {
                if r < h {
                    extend(r, buf);
                } else {
                    let j = r + 1 - h; // distance below the last frame row, 1..=gap
                    let (a, b) = taper_h.at(j);
                    let rows = buf.iter_mut().zip(bottom).zip(top);
                    if have_q {
                        let qr = &q[r * wp..(r + 1) * wp];
                        for (((d, &lo), &hi), &qv) in rows.zip(qr) {
                            *d = bg + qv + lo * a + hi * b;
                        }
                    } else {
                        for ((d, &lo), &hi) in rows {
                            *d = bg + 0.0 + lo * a + hi * b;
                        }
                    }
                }
            })?;
            for (s, g) in self.fft.buf.spec.iter_mut().zip(&self.filter) {
                *s *= *g;
            }
        }
        self.fft.inverse(h, |r, row| {
            let mut o = out.row_mut(r);
            match o.as_slice_mut() {
                Some(d) => d.copy_from_slice(&row[..w]),
                None => {
                    for (d, s) in o.iter_mut().zip(row) {
                        *d = *s;
                    }
                }
            }
        })?;
        Ok(())
    }

    /// Convenience wrapper: deconvolves `input` into a newly allocated frame.
    ///
    /// # Errors
    /// As [`Wiener::apply_into`].
    pub fn apply(&mut self, input: ArrayView2<f32>) -> Result<Array2<f32>, DeconvError> {
        let mut out = Array2::zeros((self.height, self.width));
        self.apply_into(input, out.view_mut())?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests;
