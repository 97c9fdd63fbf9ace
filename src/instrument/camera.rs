//! Camera model: expected photons → noisy 16-bit ADU frames, and ADU → photoelectrons.
//!
//! # Forward model (simulation)
//!
//! For every pixel `(row r, col c)` of the full frame, with `N` the expected number of photons
//! arriving at the pixel during the exposure (signal + background, finite, ≥ 0):
//!
//! 1. **Detection**: the expected number of photoelectrons is `λ = QE · N`
//!    (`camera.quantum_efficiency`).
//! 2. **Shot noise**: `n ~ Poisson(λ)` (`n = 0` when `λ = 0`; above `λ = 10⁸` the normal
//!    approximation `λ + √λ·z` is used, whose skewness `1/√λ ≤ 10⁻⁴` is immaterial).
//! 3. **EM gain** (only if `camera.em_excess_noise = F²` is set and `F² > 1`): the gain register
//!    multiplies each electron by an independent gamma-distributed gain of mean 1 and variance
//!    `F² − 1`, so the `n` electrons become `m ~ Gamma(shape = n/(F² − 1), scale = F² − 1)`
//!    (mean `n`, variance `n(F² − 1)`). Then `Var(m) = F²·λ`: the familiar excess-noise factor.
//!    `F² = 2` is the high-gain limit of a multiplication register (each electron's output is
//!    exponential, the sum over `n` electrons is Erlang/Gamma(n)); `F² = 1` means no excess noise.
//!    Electrons here are *input-referred*: the mean EM gain is folded into
//!    `camera.sensitivity_e_per_adu` (photoelectrons per ADU *including* the EM gain), and
//!    `camera.read_noise_e` is the read noise divided by the EM gain.
//! 4. **Read noise**: `e = m + σ(r, c)·z`, `z ~ N(0, 1)`, with `σ = camera.read_noise_e` (e⁻) or,
//!    if an sCMOS variance map is given, `σ² = variance_map[r, c] · s²` (the map is in ADU²;
//!    `s = camera.sensitivity_e_per_adu`), which *replaces* `read_noise_e`.
//! 5. **Digitisation**: `ADU = offset(r, c) + e / s`, rounded to the nearest integer (halves away
//!    from zero) and clamped to `[0, 65535]`, with `offset(r, c) = offset_map[r, c]` if an sCMOS
//!    offset map is given, else `camera.offset_adu`.
//!
//! Before rounding and clamping, `E[ADU] = offset + QE·N/s` and
//! `Var[ADU] = (F²·QE·N + σ²)/s²` (`F² = 1` without EM gain); rounding adds `1/12` ADU² when the
//! distribution is wide compared to one ADU.
//!
//! # Reproducible random numbers
//!
//! [`Camera::expose_seeded`] draws frame `k` of a simulation with seed `s` from
//! [`Camera::frame_rng`]`(s, k)`: a `ChaCha8Rng` seeded with `seed_from_u64(s)` and switched to
//! stream `k`. Frames are therefore independent of each other and of the order (or thread) they
//! are simulated in. Within a frame, pixels are drawn in row-major order, each drawing (only when
//! needed) one Poisson, one Gamma and one normal variate, in that order; the stream therefore
//! depends on the camera parameters as well as on the photons.
//!
//! # Inverse (analysis)
//!
//! `docs/conventions.md`: `e = (ADU − offset(r, c)) × s`. Quantum efficiency is **not** divided out:
//! reported "photons" are photoelectrons. [`Camera::to_photoelectrons_into`] applies this per
//! pixel, and [`Camera::read_noise_var_e2`] gives the per-pixel read-noise variance in e⁻² for
//! noise models (e.g. sCMOS-aware weights).
//!
//! # Maps
//!
//! sCMOS maps are full-frame `Array2<f32>` (rows = y, cols = x), offset in ADU, variance in ADU²;
//! reading them from TIFF is the caller's job (`camera.offset_map`, `camera.variance_map` in the
//! setup). With a map, every frame passed in must have the map's size.

use ndarray::{Array2, ArrayView2, ArrayViewMut2, Zip};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Gamma, Poisson, StandardNormal};

use crate::instrument::setup::{CameraSpec, SetupError};

/// Above this expected photoelectron count the Poisson draw uses the normal approximation.
const POISSON_NORMAL_ABOVE: f64 = 1e8;

/// Largest value of a 16-bit ADU sample.
const ADU_MAX: f64 = 65535.0;

/// Errors from building a camera or converting frames.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CameraError {
    /// The camera settings are invalid (message names the setup key).
    #[error(transparent)]
    Spec(#[from] SetupError),
    /// The setup names a map file but no map array was supplied.
    #[error("{key} is set in the setup but no {what} was supplied")]
    MissingMap {
        /// Setup key, e.g. `camera.variance_map`.
        key: &'static str,
        /// Which map, in words.
        what: &'static str,
    },
    /// An array has the wrong size.
    #[error("{what} is {}×{} px but must be {}×{} px (rows×cols) to match {reference}", got.0, got.1, expected.0, expected.1)]
    ShapeMismatch {
        /// The array that has the wrong size.
        what: &'static str,
        /// Its size (rows, cols).
        got: (usize, usize),
        /// The required size (rows, cols).
        expected: (usize, usize),
        /// What fixes the required size.
        reference: &'static str,
    },
    /// A map pixel is non-finite or out of range.
    #[error("{map}[{row}, {col}] = {value}: {requirement}")]
    BadMapValue {
        /// Which map (`offset map` or `variance map`).
        map: &'static str,
        /// Row of the bad pixel.
        row: usize,
        /// Column of the bad pixel.
        col: usize,
        /// The bad value.
        value: f32,
        /// What the value must be.
        requirement: &'static str,
    },
    /// An expected photon count is NaN, infinite or negative.
    #[error("photons[{row}, {col}] = {value}: expected photons must be finite and ≥ 0")]
    BadPhotons {
        /// Row of the bad pixel.
        row: usize,
        /// Column of the bad pixel.
        col: usize,
        /// The bad value (photons).
        value: f64,
    },
}

/// A validated camera: conversion gain, offset, quantum efficiency and noise, optionally per pixel.
#[derive(Debug, Clone)]
pub struct Camera {
    offset_adu: f64,
    sensitivity_e_per_adu: f64,
    quantum_efficiency: f64,
    read_noise_e: f64,
    em_excess_noise: Option<f64>,
    offset_map: Option<Array2<f32>>,
    variance_map: Option<Array2<f32>>,
}

impl Camera {
    /// Build a camera from setup facts plus the optional full-frame sCMOS maps (offset in ADU,
    /// variance in ADU², rows = y, cols = x), already read from their files.
    ///
    /// # Errors
    /// [`CameraError::Spec`] for out-of-range settings; [`CameraError::MissingMap`] if the spec
    /// names a map file but its array is `None` (an array without a path in the spec is accepted);
    /// [`CameraError::ShapeMismatch`] if the two maps differ in size (or are empty);
    /// [`CameraError::BadMapValue`] for a non-finite offset or a non-finite / negative variance.
    pub fn from_spec(
        spec: &CameraSpec,
        offset_map: Option<Array2<f32>>,
        variance_map: Option<Array2<f32>>,
    ) -> Result<Camera, CameraError> {
        spec.validate()?;
        if spec.offset_map.is_some() && offset_map.is_none() {
            return Err(CameraError::MissingMap {
                key: "camera.offset_map",
                what: "offset map array",
            });
        }
        if spec.variance_map.is_some() && variance_map.is_none() {
            return Err(CameraError::MissingMap {
                key: "camera.variance_map",
                what: "variance map array",
            });
        }
        if let Some(m) = &offset_map {
            check_map_values(m, "offset map", "must be finite (ADU)", |v| v.is_finite())?;
        }
        if let Some(m) = &variance_map {
            check_map_values(m, "variance map", "must be finite and ≥ 0 (ADU²)", |v| {
                v.is_finite() && v >= 0.0
            })?;
        }
        if let (Some(o), Some(v)) = (&offset_map, &variance_map) {
            if o.dim() != v.dim() {
                return Err(CameraError::ShapeMismatch {
                    what: "variance map",
                    got: v.dim(),
                    expected: o.dim(),
                    reference: "the offset map",
                });
            }
        }
        for (what, m) in [("offset map", &offset_map), ("variance map", &variance_map)] {
            if let Some(m) = m {
                if m.is_empty() {
                    return Err(CameraError::ShapeMismatch {
                        what,
                        got: m.dim(),
                        expected: (1, 1),
                        reference: "a non-empty frame (at least)",
                    });
                }
            }
        }
        Ok(Camera {
            offset_adu: spec.offset_adu,
            sensitivity_e_per_adu: spec.sensitivity_e_per_adu,
            quantum_efficiency: spec.quantum_efficiency,
            read_noise_e: spec.read_noise_e,
            em_excess_noise: spec.em_excess_noise,
            offset_map,
            variance_map,
        })
    }

    /// Frame size (rows, cols) fixed by the sCMOS maps; `None` if there are no maps (any size).
    pub fn frame_shape(&self) -> Option<(usize, usize)> {
        self.offset_map
            .as_ref()
            .or(self.variance_map.as_ref())
            .map(|m| m.dim())
    }

    /// Uniform dark offset from the setup (ADU); see [`Camera::offset_adu_at`] for the per-pixel value.
    pub fn offset_adu(&self) -> f64 {
        self.offset_adu
    }

    /// Conversion gain (photoelectrons per ADU, including any EM gain).
    pub fn sensitivity_e_per_adu(&self) -> f64 {
        self.sensitivity_e_per_adu
    }

    /// Quantum efficiency (dimensionless, in `(0, 1]`).
    pub fn quantum_efficiency(&self) -> f64 {
        self.quantum_efficiency
    }

    /// Uniform RMS read noise from the setup (e⁻); replaced per pixel by the variance map if any.
    pub fn read_noise_e(&self) -> f64 {
        self.read_noise_e
    }

    /// EMCCD excess-noise factor F² (1 to 2), `None` without EM gain.
    pub fn em_excess_noise(&self) -> Option<f64> {
        self.em_excess_noise
    }

    /// The per-pixel offset map (ADU), if any.
    pub fn offset_map(&self) -> Option<&Array2<f32>> {
        self.offset_map.as_ref()
    }

    /// The per-pixel read-noise variance map (ADU²), if any.
    pub fn variance_map(&self) -> Option<&Array2<f32>> {
        self.variance_map.as_ref()
    }

    /// Dark offset of pixel `(row, col)` (ADU): the offset map's value, else `offset_adu`.
    ///
    /// # Panics
    /// If an offset map is present and `(row, col)` lies outside it.
    #[inline]
    pub fn offset_adu_at(&self, row: usize, col: usize) -> f64 {
        match &self.offset_map {
            Some(m) => f64::from(m[(row, col)]),
            None => self.offset_adu,
        }
    }

    /// Read-noise variance of pixel `(row, col)` in e⁻² (input-referred): `variance_map·s²` if a
    /// variance map is present, else `read_noise_e²`.
    ///
    /// # Panics
    /// If a variance map is present and `(row, col)` lies outside it.
    #[inline]
    pub fn read_noise_var_e2(&self, row: usize, col: usize) -> f64 {
        match &self.variance_map {
            Some(m) => {
                f64::from(m[(row, col)]) * self.sensitivity_e_per_adu * self.sensitivity_e_per_adu
            }
            None => self.read_noise_e * self.read_noise_e,
        }
    }

    /// Mean ADU of pixel `(row, col)` for `photons` expected photons, before rounding and clamping:
    /// `offset(row, col) + QE·photons/s`.
    ///
    /// # Panics
    /// If a map is present and `(row, col)` lies outside it.
    pub fn expected_adu(&self, row: usize, col: usize, photons: f64) -> f64 {
        self.offset_adu_at(row, col)
            + self.quantum_efficiency * photons / self.sensitivity_e_per_adu
    }

    /// ADU variance of pixel `(row, col)` for `photons` expected photons, before rounding and
    /// clamping: `(F²·QE·photons + σ²(row, col))/s²` (ADU²).
    ///
    /// # Panics
    /// If a map is present and `(row, col)` lies outside it.
    pub fn variance_adu2(&self, row: usize, col: usize, photons: f64) -> f64 {
        let f2 = self.em_excess_noise.unwrap_or(1.0);
        let s = self.sensitivity_e_per_adu;
        (f2 * self.quantum_efficiency * photons + self.read_noise_var_e2(row, col)) / (s * s)
    }

    /// The random-number generator for frame `frame_index` of a simulation with `seed`:
    /// `ChaCha8Rng::seed_from_u64(seed)` switched to stream `frame_index`.
    pub fn frame_rng(seed: u64, frame_index: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(frame_index);
        rng
    }

    /// Check a frame of `dim` (rows, cols) matches the maps (if any).
    fn check_frame(&self, what: &'static str, dim: (usize, usize)) -> Result<(), CameraError> {
        match self.frame_shape() {
            Some(expected) if expected != dim => Err(CameraError::ShapeMismatch {
                what,
                got: dim,
                expected,
                reference: "the camera's sCMOS maps",
            }),
            _ => Ok(()),
        }
    }

    /// Simulate one exposure: `photons` holds the expected photons arriving at each pixel of the
    /// full frame (signal + background; rows = y, cols = x); the noisy ADU frame is written to
    /// `out` (same size). Allocates nothing.
    ///
    /// # Errors
    /// [`CameraError::ShapeMismatch`] if `out` and `photons` differ in size or do not match the
    /// maps; [`CameraError::BadPhotons`] for a NaN, infinite or negative photon count (checked
    /// before anything is written).
    pub fn expose_into<R: Rng + ?Sized>(
        &self,
        photons: ArrayView2<f64>,
        rng: &mut R,
        mut out: ArrayViewMut2<u16>,
    ) -> Result<(), CameraError> {
        self.check_frame("photon frame", photons.dim())?;
        if out.dim() != photons.dim() {
            return Err(CameraError::ShapeMismatch {
                what: "output frame",
                got: out.dim(),
                expected: photons.dim(),
                reference: "the photon frame",
            });
        }
        if let Some(((row, col), &value)) = photons
            .indexed_iter()
            .find(|(_, &v)| !(v.is_finite() && v >= 0.0))
        {
            return Err(CameraError::BadPhotons { row, col, value });
        }
        let inv_s = 1.0 / self.sensitivity_e_per_adu;
        let em_f2 = self.em_excess_noise.filter(|&f2| f2 > 1.0);
        Zip::indexed(&mut out)
            .and(&photons)
            .for_each(|(row, col), o, &n| {
                let read_sd_e = self.read_noise_var_e2(row, col).sqrt();
                let e = self.sample_electrons(rng, n, em_f2, read_sd_e);
                let adu = self.offset_adu_at(row, col) + e * inv_s;
                *o = adu.round().clamp(0.0, ADU_MAX) as u16;
            });
        Ok(())
    }

    /// Input-referred electrons of one pixel after shot, EM and read noise (steps 1–4 of the model).
    #[inline]
    fn sample_electrons<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        photons: f64,
        em_f2: Option<f64>,
        read_sd_e: f64,
    ) -> f64 {
        let lambda = self.quantum_efficiency * photons;
        let mut e = if lambda <= 0.0 {
            0.0
        } else if lambda > POISSON_NORMAL_ABOVE {
            let z: f64 = StandardNormal.sample(rng);
            lambda + lambda.sqrt() * z
        } else {
            // λ is finite and > 0 here, so `new` cannot fail; fall back to the mean regardless.
            match Poisson::new(lambda) {
                Ok(p) => p.sample(rng),
                Err(_) => lambda,
            }
        };
        if let Some(f2) = em_f2 {
            if e > 0.0 {
                let scale = f2 - 1.0;
                e = match Gamma::new(e / scale, scale) {
                    Ok(g) => g.sample(rng),
                    Err(_) => e,
                };
            }
        }
        if read_sd_e > 0.0 {
            let z: f64 = StandardNormal.sample(rng);
            e += read_sd_e * z;
        }
        e
    }

    /// [`Camera::expose_into`] with the reproducible generator [`Camera::frame_rng`]`(seed,
    /// frame_index)`; allocates nothing.
    ///
    /// # Errors
    /// As [`Camera::expose_into`].
    pub fn expose_seeded_into(
        &self,
        photons: ArrayView2<f64>,
        seed: u64,
        frame_index: u64,
        out: ArrayViewMut2<u16>,
    ) -> Result<(), CameraError> {
        let mut rng = Self::frame_rng(seed, frame_index);
        self.expose_into(photons, &mut rng, out)
    }

    /// Simulate frame `frame_index` of a simulation with `seed`, deterministic per
    /// `(seed, frame_index)` whatever the order or thread; returns a new ADU frame.
    ///
    /// # Errors
    /// As [`Camera::expose_into`].
    pub fn expose_seeded(
        &self,
        photons: ArrayView2<f64>,
        seed: u64,
        frame_index: u64,
    ) -> Result<Array2<u16>, CameraError> {
        let mut out = Array2::<u16>::zeros(photons.dim());
        self.expose_seeded_into(photons, seed, frame_index, out.view_mut())?;
        Ok(out)
    }

    /// Convert an ADU frame to photoelectrons: `e = (ADU − offset(r, c)) × s` (computed in f64);
    /// NaN stays NaN. Allocates nothing.
    ///
    /// # Errors
    /// [`CameraError::ShapeMismatch`] if `out` and `adu` differ in size or do not match the maps.
    pub fn to_photoelectrons_into(
        &self,
        adu: ArrayView2<f32>,
        mut out: ArrayViewMut2<f32>,
    ) -> Result<(), CameraError> {
        self.check_frame("ADU frame", adu.dim())?;
        if out.dim() != adu.dim() {
            return Err(CameraError::ShapeMismatch {
                what: "output frame",
                got: out.dim(),
                expected: adu.dim(),
                reference: "the ADU frame",
            });
        }
        let s = self.sensitivity_e_per_adu;
        match &self.offset_map {
            Some(map) => Zip::from(&mut out)
                .and(&adu)
                .and(map)
                .for_each(|o, &a, &off| {
                    *o = ((f64::from(a) - f64::from(off)) * s) as f32;
                }),
            None => {
                let off = self.offset_adu;
                Zip::from(&mut out).and(&adu).for_each(|o, &a| {
                    *o = ((f64::from(a) - off) * s) as f32;
                })
            }
        }
        Ok(())
    }

    /// [`Camera::to_photoelectrons_into`] into a new frame.
    ///
    /// # Errors
    /// As [`Camera::to_photoelectrons_into`].
    pub fn to_photoelectrons(&self, adu: ArrayView2<f32>) -> Result<Array2<f32>, CameraError> {
        let mut out = Array2::<f32>::zeros(adu.dim());
        self.to_photoelectrons_into(adu, out.view_mut())?;
        Ok(out)
    }
}

/// Error at the first pixel of `map` for which `ok` is false.
fn check_map_values(
    map: &Array2<f32>,
    name: &'static str,
    requirement: &'static str,
    ok: impl Fn(f32) -> bool,
) -> Result<(), CameraError> {
    match map.indexed_iter().find(|(_, &v)| !ok(v)) {
        Some(((row, col), &value)) => Err(CameraError::BadMapValue {
            map: name,
            row,
            col,
            value,
            requirement,
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::instrument::setup::Setup;
    use ndarray::Array2;

    /// Sample mean, variance, and the standard errors of both (from the 4th central moment).
    struct Stats {
        mean: f64,
        var: f64,
        se_mean: f64,
        se_var: f64,
        n: usize,
    }

    fn stats(values: impl Iterator<Item = f64> + Clone) -> Stats {
        let n = values.clone().count();
        let nf = n as f64;
        let mean = values.clone().sum::<f64>() / nf;
        let (mut m2, mut m4) = (0.0, 0.0);
        for v in values {
            let d = v - mean;
            m2 += d * d;
            m4 += d * d * d * d;
        }
        let var = m2 / (nf - 1.0);
        let m4 = m4 / nf;
        Stats {
            mean,
            var,
            se_mean: (var / nf).sqrt(),
            se_var: ((m4 - var * var) / nf).sqrt(),
            n,
        }
    }

    fn demo_spec() -> CameraSpec {
        Setup::demo().camera
    }

    fn camera(spec: &CameraSpec) -> Camera {
        Camera::from_spec(spec, None, None).unwrap()
    }

    /// Check mean and variance of a simulated uniform frame against the closed form.
    fn check_uniform(cam: &Camera, photons: f64, seed: u64) -> (Stats, f64, f64) {
        let frame = Array2::from_elem((512, 512), photons);
        let adu = cam.expose_seeded(frame.view(), seed, 0).unwrap();
        let st = stats(adu.iter().map(|&v| f64::from(v)));
        let mean = cam.offset_adu + cam.quantum_efficiency * photons / cam.sensitivity_e_per_adu;
        let s2 = cam.sensitivity_e_per_adu.powi(2);
        let var = (cam.em_excess_noise.unwrap_or(1.0) * cam.quantum_efficiency * photons
            + cam.read_noise_e.powi(2))
            / s2
            + 1.0 / 12.0;
        println!(
            "N={photons}: mean {:.4} (model {mean:.4}, se {:.4}), var {:.4} (model {var:.4}, se {:.4}), n={}",
            st.mean, st.se_mean, st.var, st.se_var, st.n
        );
        assert!(
            (st.mean - mean).abs() < 4.0 * st.se_mean,
            "N={photons}: mean {} vs model {mean} (se {})",
            st.mean,
            st.se_mean
        );
        assert!(
            (st.var - var).abs() < 4.0 * st.se_var,
            "N={photons}: var {} vs model {var} (se {})",
            st.var,
            st.se_var
        );
        (st, mean, var)
    }

    #[test]
    fn uniform_frame_mean_and_variance_match_model() {
        let cam = camera(&demo_spec());
        for (i, n) in [0.0, 3.0, 200.0, 2000.0].into_iter().enumerate() {
            check_uniform(&cam, n, 11 + i as u64);
        }
        // The accessors give the same closed form.
        assert!((cam.expected_adu(3, 4, 200.0) - 420.0).abs() < 1e-12);
        assert!((cam.variance_adu2(3, 4, 200.0) - (160.0 + 2.25) / 0.25).abs() < 1e-12);
    }

    #[test]
    fn em_excess_noise_multiplies_shot_variance() {
        for f2 in [2.0, 1.5] {
            let mut spec = demo_spec();
            spec.em_excess_noise = Some(f2);
            let cam = camera(&spec);
            for (i, n) in [5.0, 100.0].into_iter().enumerate() {
                let (st, _, _) = check_uniform(&cam, n, 21 + i as u64);
                // The excess noise must be visible: far from the plain-Poisson variance.
                let plain = (0.8 * n + 2.25) / 0.25 + 1.0 / 12.0;
                assert!(
                    (st.var - plain).abs() > 10.0 * st.se_var,
                    "F²={f2}, N={n}: var {} indistinguishable from no-EM {plain}",
                    st.var
                );
            }
        }
    }

    #[test]
    fn huge_photon_counts_use_a_consistent_approximation() {
        // λ = 4·10⁹ > 10⁸: normal branch; s = 10⁵ e/ADU keeps the ADU in range.
        let mut spec = demo_spec();
        spec.quantum_efficiency = 1.0;
        spec.read_noise_e = 0.0;
        spec.sensitivity_e_per_adu = 1e5;
        let cam = camera(&spec);
        check_uniform(&cam, 4e9, 5);
    }

    #[test]
    fn clamps_at_zero_and_full_scale() {
        // Offset 0, σ = 10 e = 10 ADU: P(ADU rounds to ≤ 0) = Φ(0.5/10) = 0.519939.
        let mut spec = demo_spec();
        spec.offset_adu = 0.0;
        spec.sensitivity_e_per_adu = 1.0;
        spec.read_noise_e = 10.0;
        let cam = camera(&spec);
        let frame = Array2::from_elem((256, 256), 0.0);
        let adu = cam.expose_seeded(frame.view(), 1, 0).unwrap();
        let n = adu.len() as f64;
        let zeros = adu.iter().filter(|&&v| v == 0).count() as f64 / n;
        let p = 0.519_939;
        let se = (p * (1.0 - p) / n).sqrt();
        println!("fraction at 0: {zeros:.5} (model {p}, se {se:.5})");
        assert!((zeros - p).abs() < 4.0 * se);
        // No wrap-around: the positive tail is where it should be (max ≈ 4–5 σ).
        let max = adu.iter().copied().max().unwrap_or(0);
        assert!((30..80).contains(&max), "max {max}");

        // Offset 65530, σ = 5 ADU: P(ADU ≥ 65534.5) = 1 − Φ(0.9) = 0.184060.
        spec.offset_adu = 65530.0;
        spec.read_noise_e = 5.0;
        let cam = camera(&spec);
        let adu = cam.expose_seeded(frame.view(), 2, 0).unwrap();
        let full = adu.iter().filter(|&&v| v == u16::MAX).count() as f64 / n;
        let p = 0.184_060;
        let se = (p * (1.0 - p) / n).sqrt();
        println!("fraction at 65535: {full:.5} (model {p}, se {se:.5})");
        assert!((full - p).abs() < 4.0 * se);
        let min = adu.iter().copied().min().unwrap_or(0);
        assert!((65490..65520).contains(&min), "min {min}");

        // Far beyond full scale: every pixel saturates.
        let cam = camera(&demo_spec());
        let bright = Array2::from_elem((16, 16), 1e7);
        let adu = cam.expose_seeded(bright.view(), 3, 0).unwrap();
        assert!(adu.iter().all(|&v| v == u16::MAX));
    }

    #[test]
    fn deterministic_per_seed_and_frame() {
        let cam = camera(&demo_spec());
        let photons = Array2::from_elem((64, 48), 100.0);
        let a = cam.expose_seeded(photons.view(), 7, 3).unwrap();
        let b = cam.expose_seeded(photons.view(), 7, 3).unwrap();
        assert_eq!(a, b);
        let differ = |x: &Array2<u16>| {
            a.iter().zip(x.iter()).filter(|(p, q)| p != q).count() as f64 / a.len() as f64
        };
        // σ ≈ 18 ADU: two independent draws coincide with probability ≈ 1/(2√π·18) ≈ 1.6 %.
        let other_frame = cam.expose_seeded(photons.view(), 7, 4).unwrap();
        let other_seed = cam.expose_seeded(photons.view(), 8, 3).unwrap();
        assert!(differ(&other_frame) > 0.95, "{}", differ(&other_frame));
        assert!(differ(&other_seed) > 0.95, "{}", differ(&other_seed));
        // The documented generator reproduces it through expose_into.
        let mut out = Array2::<u16>::zeros((64, 48));
        let mut rng = Camera::frame_rng(7, 3);
        cam.expose_into(photons.view(), &mut rng, out.view_mut())
            .unwrap();
        assert_eq!(out, a);
        // Frames simulated in parallel, in any order, equal the sequential ones.
        use rayon::prelude::*;
        let par: Vec<Array2<u16>> = (0..6u32)
            .into_par_iter()
            .rev()
            .map(|k| cam.expose_seeded(photons.view(), 7, u64::from(k)).unwrap())
            .collect();
        for (i, f) in par.iter().enumerate() {
            let k = 5 - i as u64;
            assert_eq!(f, &cam.expose_seeded(photons.view(), 7, k).unwrap());
        }
    }

    /// sCMOS test maps: column class k = c % 4 sets the variance, rows alternate the offset.
    fn scmos_maps(rows: usize, cols: usize) -> (Array2<f32>, Array2<f32>) {
        const VAR: [f32; 4] = [1.0, 4.0, 25.0, 100.0];
        let off = Array2::from_shape_fn((rows, cols), |(r, c)| {
            100.0 + 10.0 * (c % 4) as f32 + 0.25 * (r % 2) as f32
        });
        let var = Array2::from_shape_fn((rows, cols), |(_, c)| VAR[c % 4]);
        (off, var)
    }

    #[test]
    fn scmos_maps_set_per_pixel_offset_and_variance() {
        let (rows, cols) = (512, 256);
        let (off, var) = scmos_maps(rows, cols);
        let mut spec = demo_spec();
        spec.offset_map = Some("off.tif".into());
        spec.variance_map = Some("var.tif".into());
        let cam = Camera::from_spec(&spec, Some(off.clone()), Some(var.clone())).unwrap();
        assert_eq!(cam.frame_shape(), Some((rows, cols)));
        // Read-noise variance in e² is the map times s² (the setup's 1.5 e is replaced).
        assert_eq!(cam.read_noise_var_e2(0, 2), 25.0 * 0.25);
        assert_eq!(cam.offset_adu_at(1, 3), 130.25);

        let n_ph = 5.0; // shot variance QE·N/s² = 16 ADU²
        let photons = Array2::from_elem((rows, cols), n_ph);
        let adu = cam.expose_seeded(photons.view(), 99, 0).unwrap();
        for k in 0..4 {
            for parity in 0..2 {
                let vals = adu
                    .indexed_iter()
                    .filter(|((r, c), _)| c % 4 == k && r % 2 == parity)
                    .map(|(_, &v)| f64::from(v));
                let st = stats(vals);
                let (r0, c0) = (parity, k);
                let mean = f64::from(off[(r0, c0)]) + 0.8 * n_ph / 0.5;
                let model_var = 0.8 * n_ph / 0.25 + f64::from(var[(r0, c0)]) + 1.0 / 12.0;
                println!(
                    "class k={k} parity={parity}: mean {:.3} (model {mean}), var {:.3} (model {model_var:.3}, se {:.3})",
                    st.mean, st.var, st.se_var
                );
                assert!((st.mean - mean).abs() < 4.0 * st.se_mean);
                assert!((st.var - model_var).abs() < 4.0 * st.se_var);
                assert!((cam.variance_adu2(r0, c0, n_ph) + 1.0 / 12.0 - model_var).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn to_photoelectrons_inverts_the_mean() {
        let (rows, cols) = (8, 12);
        let (off, var) = scmos_maps(rows, cols);
        let cam = Camera::from_spec(&demo_spec(), Some(off), Some(var)).unwrap();
        // ADU = offset(px) + q/s with s = 0.5: exact in f32, so the inverse must be exact.
        let q = Array2::from_shape_fn((rows, cols), |(r, c)| 0.5 * (r * cols + c) as f64);
        let adu = Array2::from_shape_fn((rows, cols), |(r, c)| {
            (cam.offset_adu_at(r, c) + q[(r, c)] / 0.5) as f32
        });
        let e = cam.to_photoelectrons(adu.view()).unwrap();
        for ((r, c), &v) in e.indexed_iter() {
            assert_eq!(f64::from(v), q[(r, c)], "pixel ({r}, {c})");
        }
        // The model mean maps back to QE·N photoelectrons (no QE division, docs/conventions.md).
        let mean_adu =
            Array2::from_shape_fn((rows, cols), |(r, c)| cam.expected_adu(r, c, 250.0) as f32);
        let e = cam.to_photoelectrons(mean_adu.view()).unwrap();
        assert!(e.iter().all(|&v| (v - 200.0).abs() < 1e-4));

        // Statistically: mean photoelectrons of a simulated uniform frame is QE·N.
        let cam = camera(&demo_spec());
        let photons = Array2::from_elem((256, 256), 250.0);
        let adu = cam.expose_seeded(photons.view(), 4, 0).unwrap();
        let adu = adu.mapv(f32::from);
        let e = cam.to_photoelectrons(adu.view()).unwrap();
        let st = stats(e.iter().map(|&v| f64::from(v)));
        println!("mean e: {:.4} (model 200, se {:.4})", st.mean, st.se_mean);
        assert!((st.mean - 200.0).abs() < 4.0 * st.se_mean);
    }

    #[test]
    fn rejects_bad_inputs() {
        let spec = demo_spec();
        let cam = camera(&spec);
        let mut out = Array2::<u16>::zeros((4, 4));
        let mut photons = Array2::from_elem((4, 4), 1.0);
        for bad in [f64::NAN, -1.0, f64::INFINITY] {
            photons[(2, 1)] = bad;
            let e = cam.expose_seeded_into(photons.view(), 0, 0, out.view_mut());
            assert!(
                matches!(e, Err(CameraError::BadPhotons { row: 2, col: 1, .. })),
                "{e:?}"
            );
        }
        assert!(out.iter().all(|&v| v == 0), "frame written despite error");
        photons[(2, 1)] = 1.0;
        let mut small = Array2::<u16>::zeros((4, 3));
        assert!(matches!(
            cam.expose_seeded_into(photons.view(), 0, 0, small.view_mut()),
            Err(CameraError::ShapeMismatch { .. })
        ));

        // Maps fix the frame size.
        let (off, var) = scmos_maps(6, 6);
        let cam = Camera::from_spec(&spec, Some(off.clone()), Some(var.clone())).unwrap();
        let e = cam.expose_seeded(photons.view(), 0, 0).unwrap_err();
        assert!(e.to_string().contains("4×4 px but must be 6×6 px"), "{e}");
        let adu = Array2::<f32>::zeros((4, 4));
        assert!(matches!(
            cam.to_photoelectrons(adu.view()),
            Err(CameraError::ShapeMismatch { .. })
        ));

        // Map problems.
        let (off4, _) = scmos_maps(4, 4);
        assert!(matches!(
            Camera::from_spec(&spec, Some(off4), Some(var.clone())),
            Err(CameraError::ShapeMismatch { .. })
        ));
        let mut bad_var = var.clone();
        bad_var[(1, 2)] = -1.0;
        let e = Camera::from_spec(&spec, None, Some(bad_var)).unwrap_err();
        assert!(e.to_string().starts_with("variance map[1, 2] = -1"), "{e}");
        let mut bad_off = off.clone();
        bad_off[(0, 5)] = f32::NAN;
        let e = Camera::from_spec(&spec, Some(bad_off), None).unwrap_err();
        assert!(
            matches!(e, CameraError::BadMapValue { row: 0, col: 5, .. }),
            "{e}"
        );
        assert!(matches!(
            Camera::from_spec(&spec, Some(Array2::zeros((0, 3))), None),
            Err(CameraError::ShapeMismatch { .. })
        ));

        // The setup names a map that was not supplied.
        let mut with_path = spec.clone();
        with_path.variance_map = Some("var.tif".into());
        let e = Camera::from_spec(&with_path, Some(off), None).unwrap_err();
        assert!(e.to_string().contains("camera.variance_map"), "{e}");

        // Invalid settings are reported with their setup key.
        let mut bad = spec.clone();
        bad.sensitivity_e_per_adu = 0.0;
        let e = Camera::from_spec(&bad, None, None).unwrap_err();
        assert!(
            e.to_string().contains("camera.sensitivity_e_per_adu"),
            "{e}"
        );
    }
}
