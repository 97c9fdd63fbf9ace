//! Experimental 3D PSF model: a tricubic B-spline through a channel's calibrated PSF stack (as SMAP /
//! fit3Dcspline do for astigmatic PSFs), with analytic derivatives in x, y and z.
//!
//! # Model
//! The calibration's PSF stack of a channel (`Profile::psf_stacks[c][k]`, sub-pixel registered and averaged
//! beads, bead reference point at window position `origin_px`) samples the
//! pixel-integrated PSF `P(Δx, Δy, z)` at offsets `Δ = pixel centre − emitter` on the pixel grid and at the
//! calibration depths `z_k = z₀ + k·Δz`. Sample index coordinates are `u = Δx + ox − ½`, `v = Δy + oy − ½`,
//! `w = (z − z₀)/Δz`. The interpolant is the tensor-product cubic B-spline
//! `P(u, v, w) = Σ C[a][b][c]·β(w − a)·β(v − b)·β(u − c)` whose control coefficients `C` are solved so that
//! the spline passes through every sample (separable tridiagonal solves, natural end conditions: zero second
//! derivative at both ends of each axis, which extends the grid by one control point per side). Outside the
//! sampled box the model is 0 laterally and clamped to the end planes in z; negative values (undershoot, or a
//! noisy background-subtracted stack) are clamped to 0.
//!
//! Before interpolation every plane is cleaned of the calibration's noise and pedestal (`clean_plane`): the
//! PSF's support is found on a blurred copy, the far field's median is removed as pedestal, pixels outside the
//! support are set to 0 — noise left in the far field and clipped at 0 would otherwise act as a pedestal of a
//! few % of the unit sum, which the fit would pay for in photons. Each cleaned plane then sums to the fraction
//! of an emitter's light inside the window at that depth when the calibration knows it (from the setup's
//! model PSF, see `SplineModel::build_with_energy`), else to 1: the fitted photon count is then the emitter's
//! whole light, not the part of it that the window holds.
//!
//! # Evaluation
//! For one emitter on a `w × h` window every pixel shares the same fractional offset, so the 64-term
//! tensor sum is done separably: contract the 4 control planes in z (value and ∂/∂z), then rows in x, then
//! columns in y — about 40 multiply–adds per pixel for value + 3 derivatives, in `f32` (the stored
//! coefficients' precision, 8 lanes per AVX2 instruction; the outputs are `f64`), nothing allocated after the
//! [`SplineScratch`] has grown once.
//!
//! # Storage
//! The control coefficients are built once per calibration (`ckm calibrate`) and stored in the profile as
//! `psf_spline_1.tif`, `psf_spline_2.tif` (32-bit float, `nz + 2` pages of `(ny + 2) × (nx + 2)`) with
//! `psf_spline.json` (grid, origin, photon split between the channels, residuals); profiles without these
//! files get the spline built on load.

mod build;
mod eval;
mod lanes;
#[cfg(test)]
mod tests;

pub use eval::{full_runs, PsfWindow, Run, SplineScratch};

use std::path::Path;

use ndarray::Array2;
use serde::{Deserialize, Serialize};

/// Default Gaussian smoothing (σ, nm) of calibrated stacks along z before interpolation.
pub const DEFAULT_Z_SMOOTH_NM: f64 = 250.0;

/// Schema string of `psf_spline.json`.
pub const SPLINE_SCHEMA: &str = "ckm-psf-spline/1";

/// Errors building or reading a spline PSF.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SplineError {
    /// The stack cannot be interpolated (too few planes, uneven z, wrong sizes, no finite plane).
    #[error("PSF spline: {0}")]
    Input(String),
    /// Reading or writing the stored spline failed.
    #[error("{path}: {problem}")]
    File {
        /// File involved.
        path: String,
        /// What went wrong.
        problem: String,
    },
}

/// Slack after the coefficients and the contraction buffers: the loops of
/// [`SplinePsf::eval_runs_inline`] work in whole 8-lane chunks and read (and, in the buffers, write) up to
/// 7 values past a row's end, plus the 3 of the x stencil.
pub(super) const LANE_PAD: usize = 16;

/// Metadata of a stored spline (`psf_spline.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplineInfo {
    /// Schema (`ckm-psf-spline/1`).
    pub schema: String,
    /// Samples per channel: (nx, ny, nz).
    pub samples: (usize, usize, usize),
    /// Depth of the first plane (nm).
    pub z0_nm: f64,
    /// Plane spacing (nm).
    pub dz_nm: f64,
    /// Bead reference point (row, col; px, first pixel centre 0.5) in each channel's window.
    pub origin_px: [(f64, f64); 2],
    /// Fraction of an emitter's photons detected in channel 1 (the rest in channel 2).
    pub channel_fraction: f64,
    /// Rms residual (relative to the peak) of the model against held-out calibration beads, per channel,
    /// when measured at calibration.
    pub held_out_rms_rel: [Option<f64>; 2],
    /// Gaussian smoothing σ (nm) applied to the stacks along z before interpolation; absent in files written
    /// before it was recorded (unknown: such profiles used 0 or 250 nm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_smooth_nm: Option<f64>,
}

/// A tricubic B-spline PSF of one channel (see the module docs).
#[derive(Debug, Clone)]
pub struct SplinePsf {
    nx: usize,
    ny: usize,
    nz: usize,
    z0_nm: f64,
    dz_nm: f64,
    /// (row, col) px of the reference point in the sample window.
    origin_px: (f64, f64),
    /// Control coefficients `(nz + 2) × (ny + 2) × (nx + 2)`, x fastest; single precision, as stored in the
    /// profile (a model built at calibration and the same model read back are then identical, and the
    /// evaluation reads half the memory: the 4 planes of one depth cell are ≈ 70 kB for a 63 px window);
    /// then [`LANE_PAD`] zeros (the 8-lane loops read whole chunks).
    coef: Vec<f32>,
}

impl SplinePsf {
    /// Sample window size (nx, ny) px.
    pub fn window_px(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// Depth range covered by the planes (nm).
    pub fn z_range_nm(&self) -> (f64, f64) {
        (self.z0_nm, self.z0_nm + (self.nz - 1) as f64 * self.dz_nm)
    }

    /// Plane spacing (nm).
    pub fn dz_nm(&self) -> f64 {
        self.dz_nm
    }

    /// Depth samples (planes) of the model.
    pub fn planes(&self) -> usize {
        self.nz
    }

    /// Reference point (row, col) px in the sample window.
    pub fn origin_px(&self) -> (f64, f64) {
        self.origin_px
    }

    /// Control coefficients as `nz + 2` planes of `(ny + 2) × (nx + 2)` (for storage).
    pub fn to_planes(&self) -> Vec<Array2<f32>> {
        let (ex, ey) = (self.nx + 2, self.ny + 2);
        (0..self.nz + 2)
            .map(|k| Array2::from_shape_fn((ey, ex), |(r, c)| self.coef[(k * ey + r) * ex + c]))
            .collect()
    }

    /// Rebuild from stored control planes (see [`SplinePsf::to_planes`]).
    ///
    /// # Errors
    /// Plane count or sizes inconsistent with `samples`, non-finite values.
    pub fn from_planes(
        planes: &[Array2<f32>],
        samples: (usize, usize, usize),
        z0_nm: f64,
        dz_nm: f64,
        origin_px: (f64, f64),
    ) -> Result<Self, SplineError> {
        let (nx, ny, nz) = samples;
        if nx < 4 || ny < 4 || nz < 4 || planes.len() != nz + 2 {
            return Err(SplineError::Input(format!(
                "{} control planes for {nx}×{ny}×{nz} samples",
                planes.len()
            )));
        }
        if !(dz_nm.is_finite() && dz_nm > 0.0 && z0_nm.is_finite()) {
            return Err(SplineError::Input("bad z grid".into()));
        }
        let mut coef = Vec::with_capacity((nx + 2) * (ny + 2) * (nz + 2));
        for p in planes {
            if p.dim() != (ny + 2, nx + 2) {
                return Err(SplineError::Input("control plane of the wrong size".into()));
            }
            for &v in p.iter() {
                if !v.is_finite() {
                    return Err(SplineError::Input("non-finite control coefficient".into()));
                }
                coef.push(v);
            }
        }
        coef.resize(coef.len() + LANE_PAD, 0.0);
        Ok(Self {
            nx,
            ny,
            nz,
            z0_nm,
            dz_nm,
            origin_px,
            coef,
        })
    }
}

/// The spline PSFs of both channels with the photon split: what the joint MLE needs from a calibration.
#[derive(Debug, Clone)]
pub struct SplineModel {
    /// Per channel.
    pub psf: [SplinePsf; 2],
    /// Fraction of photons in channel 1.
    pub channel_fraction: f64,
    /// Held-out residuals (see [`SplineInfo::held_out_rms_rel`]).
    pub held_out_rms_rel: [Option<f64>; 2],
    /// Gaussian smoothing σ (nm) of the stacks along z before interpolation (see
    /// [`SplineInfo::z_smooth_nm`]); `None` when unknown (a file that did not record it).
    pub z_smooth_nm: Option<f64>,
}

impl SplineModel {
    /// Build both channels' splines from a profile's stacks.
    ///
    /// # Errors
    /// As [`SplinePsf::build`]; a fraction outside (0, 1).
    pub fn build(
        stacks: &[Vec<Array2<f32>>],
        z_nm: &[f64],
        origin_px: [(f64, f64); 2],
        channel_fraction: f64,
        z_smooth_nm: f64,
    ) -> Result<Self, SplineError> {
        Self::build_with_energy(stacks, z_nm, origin_px, channel_fraction, z_smooth_nm, None)
    }

    /// As [`SplineModel::build`], each channel's planes summing to `energy[c][k]`, the fraction of an
    /// emitter's light inside the window at depth `z_nm[k]` (see [`SplinePsf::build_with_energy`]).
    ///
    /// # Errors
    /// As [`SplinePsf::build_with_energy`]; a fraction outside (0, 1).
    pub fn build_with_energy(
        stacks: &[Vec<Array2<f32>>],
        z_nm: &[f64],
        origin_px: [(f64, f64); 2],
        channel_fraction: f64,
        z_smooth_nm: f64,
        energy: Option<&[Vec<f64>; 2]>,
    ) -> Result<Self, SplineError> {
        if stacks.len() != 2 {
            return Err(SplineError::Input(format!(
                "{} PSF stacks, need 2",
                stacks.len()
            )));
        }
        if !(channel_fraction > 0.0 && channel_fraction < 1.0) {
            return Err(SplineError::Input(format!(
                "channel fraction {channel_fraction} outside (0, 1)"
            )));
        }
        Ok(Self {
            psf: [
                SplinePsf::build_with_energy(
                    &stacks[0],
                    z_nm,
                    origin_px[0],
                    z_smooth_nm,
                    energy.map(|e| e[0].as_slice()),
                )?,
                SplinePsf::build_with_energy(
                    &stacks[1],
                    z_nm,
                    origin_px[1],
                    z_smooth_nm,
                    energy.map(|e| e[1].as_slice()),
                )?,
            ],
            channel_fraction,
            held_out_rms_rel: [None; 2],
            z_smooth_nm: Some(z_smooth_nm),
        })
    }

    /// Write `psf_spline.json`, `psf_spline_1.tif`, `psf_spline_2.tif` into `dir`.
    ///
    /// # Errors
    /// I/O errors.
    pub fn save(&self, dir: &Path) -> Result<(), SplineError> {
        let p0 = &self.psf[0];
        let info = SplineInfo {
            schema: SPLINE_SCHEMA.into(),
            samples: (p0.nx, p0.ny, p0.nz),
            z0_nm: p0.z0_nm,
            dz_nm: p0.dz_nm,
            origin_px: [self.psf[0].origin_px, self.psf[1].origin_px],
            channel_fraction: self.channel_fraction,
            held_out_rms_rel: self.held_out_rms_rel,
            z_smooth_nm: self.z_smooth_nm,
        };
        let err = |p: &Path, e: String| SplineError::File {
            path: p.display().to_string(),
            problem: e,
        };
        for c in 0..2 {
            let p = dir.join(format!("psf_spline_{}.tif", c + 1));
            crate::io::tiff::write_stack_f32(&p, &self.psf[c].to_planes())
                .map_err(|e| err(&p, e.to_string()))?;
        }
        let p = dir.join("psf_spline.json");
        let json = serde_json::to_string_pretty(&info).map_err(|e| err(&p, e.to_string()))?;
        crate::util::write_atomic(&p, json.as_bytes()).map_err(|e| err(&p, e.to_string()))
    }

    /// Read a stored spline from `dir`; `Ok(None)` if `psf_spline.json` is absent.
    ///
    /// # Errors
    /// Malformed or inconsistent files.
    pub fn load(dir: &Path) -> Result<Option<Self>, SplineError> {
        let p = dir.join("psf_spline.json");
        if !p.exists() {
            return Ok(None);
        }
        let err = |p: &Path, e: String| SplineError::File {
            path: p.display().to_string(),
            problem: e,
        };
        let text = std::fs::read_to_string(&p).map_err(|e| err(&p, e.to_string()))?;
        let info: SplineInfo = serde_json::from_str(&text).map_err(|e| err(&p, e.to_string()))?;
        if info.schema != SPLINE_SCHEMA {
            return Err(err(
                &p,
                format!("schema {:?}, expected {SPLINE_SCHEMA:?}", info.schema),
            ));
        }
        if !(info.channel_fraction > 0.0 && info.channel_fraction < 1.0) {
            return Err(err(&p, "channel_fraction outside (0, 1)".into()));
        }
        let mut psf = Vec::new();
        for c in 0..2 {
            let pc = dir.join(format!("psf_spline_{}.tif", c + 1));
            let planes = crate::io::tiff::read_stack(&pc).map_err(|e| err(&pc, e.to_string()))?;
            psf.push(
                SplinePsf::from_planes(
                    &planes,
                    info.samples,
                    info.z0_nm,
                    info.dz_nm,
                    info.origin_px[c],
                )
                .map_err(|e| err(&pc, e.to_string()))?,
            );
        }
        let p2 = psf.pop();
        let p1 = psf.pop();
        match (p1, p2) {
            (Some(a), Some(b)) => Ok(Some(Self {
                psf: [a, b],
                channel_fraction: info.channel_fraction,
                held_out_rms_rel: info.held_out_rms_rel,
                z_smooth_nm: info.z_smooth_nm,
            })),
            _ => Err(err(&p, "missing channel".into())),
        }
    }
}

/// Fraction of photons in channel 1 from bead windows of both channels: for each pair of equal-size,
/// background-subtracted windows (channel 1, channel 2) of the same bead at the same plane, `s₁/(s₁ + s₂)`;
/// the median over pairs. `None` without a pair of positive sums.
pub fn channel_fraction_from_sums(pairs: &[(f64, f64)]) -> Option<f64> {
    let mut v: Vec<f64> = pairs
        .iter()
        .filter(|(a, b)| a.is_finite() && b.is_finite() && *a > 0.0 && *b > 0.0)
        .map(|(a, b)| a / (a + b))
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Some(v[v.len() / 2])
}

/// Sum of `img − bg` (e⁻) over the `(2·half + 1)²` pixels around `(x, y)` px (centre convention), clipped to
/// the image.
pub fn window_sum(img: &Array2<f32>, x: f64, y: f64, half: i64, bg: f32) -> f64 {
    let (h, w) = img.dim();
    if !(x.is_finite() && y.is_finite()) {
        return f64::NAN;
    }
    let (c0, r0) = (x.floor() as i64, y.floor() as i64);
    let mut s = 0.0;
    for r in (r0 - half).max(0)..(r0 + half + 1).min(h as i64) {
        for c in (c0 - half).max(0)..(c0 + half + 1).min(w as i64) {
            s += f64::from(img[(r as usize, c as usize)] - bg);
        }
    }
    s
}
