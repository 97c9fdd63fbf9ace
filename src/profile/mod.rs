//! The calibration profile: what `ckm calibrate` writes and localisation loads (format: `calib/README.md`).
//!
//! A profile is a directory:
//! * `profile.json` — schema `ckm-calibration/1`: setup, z axis, summary, channel maps, disparity→z tables,
//!   lateral tables, fit orientation, widths, precision model, metadata;
//! * `psf_focus_1.tif`, `psf_focus_2.tif` — the in-focus PSF of each channel (32-bit float, unit sum), the
//!   kernel point localisation deconvolves with;
//! * `psf_stack_1.tif`, `psf_stack_2.tif` — the PSF of each channel at every calibration plane (32-bit float,
//!   one page per plane, unit sum);
//! * `plane_maps.json` — the piecewise-affine channel map of every plane (for the dense depth-map mode);
//! * `fiducials.csv` — every bead position in every plane and channel;
//! * `psf_spline.json`, `psf_spline_1.tif`, `psf_spline_2.tif` — optional: the tricubic spline PSF of each
//!   channel built from the stacks ([`crate::profile::spline`]), for the spline-MLE method; built on load when absent.
//!
//! The directory is written to a temporary sibling and renamed into place, so a reader never sees half a profile.

pub mod beads;
pub mod channel_map;
pub mod map_model;
pub mod smooth_map;
pub mod spline;
pub mod ztable;

use std::path::{Path, PathBuf};

use ndarray::Array2;
use serde::{Deserialize, Serialize};

use crate::instrument::setup::Setup;
use crate::profile::channel_map::{PiecewiseAffine, PiecewiseParts};
use crate::profile::map_model::{CandidateScore, ChannelMap};
use crate::profile::smooth_map::{SmoothMap, SmoothMapParts};
use crate::profile::ztable::{LateralTable, SectionTables, ZTable};
use crate::util::geometry::{Affine2, Rect};

/// Schema string of profiles written by this version.
pub const PROFILE_SCHEMA: &str = "ckm-calibration/1";

/// Errors reading or writing a profile.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ProfileError {
    /// File system error.
    #[error("{path}: {source}")]
    Io {
        /// Path involved.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// Not a profile directory.
    #[error("{0}: not a CKM calibration profile (no profile.json)")]
    NotAProfile(PathBuf),
    /// The profile was written by an incompatible CKM version.
    #[error("{path}: calibration schema {found:?} is not supported by this CKM (expects {expected:?}); recalibrate")]
    Schema {
        /// Profile path.
        path: PathBuf,
        /// Schema found.
        found: String,
        /// Schema expected.
        expected: &'static str,
    },
    /// A file of the profile is malformed.
    #[error("{path}: {problem}")]
    Malformed {
        /// File.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// The destination exists.
    #[error("{0} exists (use --force to replace it)")]
    Exists(PathBuf),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ProfileError + '_ {
    move |source| ProfileError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn piecewise_name() -> String {
    map_model::PIECEWISE.into()
}

fn nan() -> f64 {
    f64::NAN
}

/// The summary printed by `ckm calibrate --json` and `ckm calibration show`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationSummary {
    /// Profile schema.
    pub schema: String,
    /// Profile id (hex; content hash of the source stack and parameters).
    pub id: String,
    /// Beads used for the maps and tables.
    pub beads_used: usize,
    /// Bead candidates found in the reference plane, per channel.
    pub beads_detected: [usize; 2],
    /// Beads paired across channels.
    pub beads_paired: usize,
    /// Paired beads rejected: too close to the edge.
    pub beads_rejected_edge: usize,
    /// Paired beads rejected: a neighbour closer than the isolation distance.
    pub beads_rejected_neighbour: usize,
    /// Paired beads rejected: too bright (aggregates).
    pub beads_rejected_aggregate: usize,
    /// Turning points (focus) of the first and second channel (nm, calibration z).
    pub channel_focus_nm: [f64; 2],
    /// Nominal focus: mean of the two turning points (thesis Eq. 4.3) (nm).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub nominal_focus_nm: f64,
    /// Measured focus offset between the channels, second − first (nm).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub focus_separation_nm: f64,
    /// |d disparity / d z| at the nominal focus (nm per nm).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub responsivity_nm_per_nm: f64,
    /// The same in camera pixels per µm of depth.
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub responsivity_px_per_um: f64,
    /// Depth range where the disparity table is monotone and reliable (nm).
    pub usable_z_range_nm: [f64; 2],
    /// Per-plane re-localisation rms error of the focus channel map (nm).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub map_residual_nm: f64,
    /// Leave-one-out rms error of the chosen focus map on beads inside the hull of the others (nm).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub map_loo_residual_nm: f64,
    /// The same leave-one-out test with a single global affine (nm).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub affine_loo_residual_nm: f64,
    /// Model of the focus map, chosen by leave-one-out cross-validation (`piecewise-affine`, `affine`,
    /// `polynomial-2`, `polynomial-3`, `thin-plate(λ=…)`).
    #[serde(default = "piecewise_name")]
    pub map_model: String,
    /// Leave-one-out rms error of the chosen map on beads on the hull of the others (extrapolation; nm).
    #[serde(default = "nan", deserialize_with = "crate::util::nan_serde::f64")]
    pub map_loo_hull_nm: f64,
    /// Every candidate map's leave-one-out errors (px), as scored by the model choice.
    #[serde(default)]
    pub map_candidates: Vec<CandidateScore>,
    /// Rms z error of the tables on the calibration beads over the usable range (nm).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub lut_residual_nm: f64,
    /// Slope of table z versus stage z on the calibration beads.
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub lut_slope: f64,
    /// Kind of curve of the global disparity table (chosen by cross-validation).
    pub z_table_curve: String,
    /// Field sections with their own table (the rest use the global one).
    pub sections_with_table: usize,
    /// Number of calibration planes.
    pub planes: usize,
    /// Offset (x, y; nm) between the pipeline's position of an emitter and its true position, predicted by
    /// localising the setup's PSF model at the first channel's turning point; subtracted by `ckm localize`.
    /// Absent in profiles made before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_lateral_offset_nm: Option<[f64; 2]>,
    /// Photometry of the Gaussian method: the flux its fit on deconvolved frames measures per photon of each
    /// channel's calibrated PSF, versus depth; `ckm localize` divides by it so that `intensity` is photons.
    /// Absent in profiles made before it existed (then computed when a localiser is built).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intensity_scale: Option<IntensityScale>,
    /// What the calibration's user should know about it, one sentence each with what to do (too few beads, a
    /// crowded slide, a channel map whose error costs z precision, poor extrapolation at the field's edges);
    /// empty when there is nothing to say (see `calibrate::warnings`). Absent in older profiles.
    #[serde(default)]
    pub warnings: Vec<String>,
    /// Every bead pair found in the middle plane, what became of it and its residuals (see
    /// [`beads::BeadEntry`]). Absent in older profiles.
    #[serde(default)]
    pub beads: Vec<beads::BeadEntry>,
}

/// Flux per photon (dimensionless) of the Gaussian method's fit on deconvolved frames, per channel, at depths
/// of the calibration z axis (see [`CalibrationSummary::intensity_scale`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntensityScale {
    /// Depths (nm, calibration z axis), increasing.
    pub z_nm: Vec<f64>,
    /// Flux per photon of channel 1 and channel 2 at each depth.
    pub per_photon: [Vec<f64>; 2],
}

impl IntensityScale {
    /// No correction (flux per photon 1 at every depth).
    pub fn identity() -> Self {
        Self {
            z_nm: Vec::new(),
            per_photon: [Vec::new(), Vec::new()],
        }
    }

    /// Flux per photon of channel `c` at depth `z_nm` (nm): linear between the depths, the end values beyond
    /// them, 1 without a table or for a non-finite depth.
    pub fn at(&self, c: usize, z_nm: f64) -> f64 {
        let t = &self.per_photon[c.min(1)];
        let z = &self.z_nm;
        if t.is_empty() || t.len() != z.len() || !z_nm.is_finite() {
            return 1.0;
        }
        if z_nm <= z[0] {
            return t[0];
        }
        if z_nm >= z[z.len() - 1] {
            return t[t.len() - 1];
        }
        let i = z.partition_point(|&v| v <= z_nm).clamp(1, z.len() - 1);
        let f = (z_nm - z[i - 1]) / (z[i] - z[i - 1]);
        t[i - 1] + f * (t[i] - t[i - 1])
    }
}

/// Counts and positions of the bead fiducials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fiducials {
    /// Per bead: reference-channel position at the focus plane (px, channel 1 region).
    pub focus_positions_px: Vec<[f64; 4]>,
}

/// The deconvolution PSFs' conventions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PsfInfo {
    /// Side of the PSF windows (px).
    pub window_px: usize,
    /// Position (row, col; px, centre of first pixel 0.5) inside each channel's PSF window of the bead's
    /// reference point — the zero-shift origin for deconvolution.
    pub origin_px: [(f64, f64); 2],
    /// Calibration plane whose PSF each channel deconvolves with (its turning point).
    pub deconvolution_plane: [usize; 2],
    /// Wiener noise-to-signal ratio used in calibration; localisation must use the same.
    pub nsr: f64,
    /// Fit window side (px) on deconvolved images.
    pub fit_window_px: usize,
}

/// Channel maps: positions of channel 1 (px in its region) → positions in channel 2 (px in its region).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelMaps {
    /// Plane index of the nominal focus.
    pub focus_plane: usize,
    /// Global affine at focus (coarse pairing; fallback outside the triangulation).
    pub affine: Affine2,
    /// Piecewise-affine map at focus (Delaunay over the fiducials).
    pub piecewise: PiecewiseParts,
    /// The smooth map at focus when calibration chose one over the piecewise map (see
    /// [`map_model::choose`]); absent: the piecewise map is used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub smooth: Option<SmoothMapParts>,
    /// Unit vector (channel-1 px axes) of the disparity direction, oriented so disparity grows with z.
    pub disparity_dir: (f64, f64),
}

/// Precision diagnostics of the calibration beads (localisation derives its uncertainties from the coloured-noise
/// sandwich; these ratios show how far white-noise least-squares errors are from the measured scatter).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrecisionModel {
    /// Scale of the reported x, y errors per channel (measured/reported), from consecutive-plane differences.
    pub lateral_scale: [f64; 2],
    /// Scale of the propagated disparity error (measured/reported).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub disparity_scale: f64,
    /// Per plane: measured lateral precision of each channel's corrected position (px), NaN where unknown.
    #[serde(deserialize_with = "crate::util::nan_serde::vec2_f64")]
    pub lateral_sigma_px: [Vec<f64>; 2],
}

/// A calibration profile (see the module docs).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Profile {
    /// Schema (`ckm-calibration/1`).
    pub schema: String,
    /// Summary (as `ckm calibrate --json`).
    pub summary: CalibrationSummary,
    /// CKM version that wrote the profile.
    pub ckm_version: String,
    /// Creation time (seconds since the Unix epoch).
    pub created_unix_s: u64,
    /// Source stack file name, if known.
    pub source_file: Option<String>,
    /// SHA-256 of the source stack, if known.
    pub source_sha256: Option<String>,
    /// Calibration parameters (as given).
    pub params: serde_json::Value,
    /// The instrument setup.
    pub setup: Setup,
    /// Frame size (width, height) px.
    pub frame_size_px: (usize, usize),
    /// Channel regions in the frame.
    pub rects: [Rect; 2],
    /// Depth of each calibration plane (nm).
    pub z_nm: Vec<f64>,
    /// Deconvolution PSF conventions.
    pub psf: PsfInfo,
    /// Channel maps at focus.
    pub maps: ChannelMaps,
    /// Global disparity → z table.
    pub z_table: ZTable,
    /// Per-section tables.
    pub sections: SectionTables,
    /// Lateral correction table per channel (px versus z, relative to the channel's turning point).
    pub lateral: [LateralTable; 2],
    /// Fixed orientation θ (rad) of the deconvolved spots per channel.
    pub fit_theta_rad: [f64; 2],
    /// Median fitted widths (σx, σy px) per plane per channel; NaN where unknown.
    #[serde(deserialize_with = "crate::util::nan_serde::vec2_pair_f64")]
    pub widths_px: [Vec<(f64, f64)>; 2],
    /// Precision model.
    pub precision: PrecisionModel,
    /// Bead fiducials.
    pub fiducials: Fiducials,
    /// In-focus PSF per channel (not in profile.json; `psf_focus_*.tif`).
    #[serde(skip)]
    pub psf_focus: Vec<Array2<f32>>,
    /// PSF stacks per channel (not in profile.json; `psf_stack_*.tif`).
    #[serde(skip)]
    pub psf_stacks: Vec<Vec<Array2<f32>>>,
    /// Per-plane channel maps (not in profile.json; `plane_maps.json`).
    #[serde(skip)]
    pub plane_maps: Vec<Option<PiecewiseParts>>,
    /// Bead positions per plane (not in profile.json; `fiducials.csv`): (bead, plane, x1, y1, x2, y2) px.
    #[serde(skip)]
    pub fiducial_rows: Vec<(usize, usize, f64, f64, f64, f64)>,
    /// Spline PSFs of both channels (not in profile.json; `psf_spline*`), `None` if the stacks cannot be
    /// interpolated.
    #[serde(skip)]
    pub spline: Option<std::sync::Arc<crate::profile::spline::SplineModel>>,
}

impl Profile {
    /// The focus channel map, rebuilt from its parts.
    ///
    /// # Errors
    /// Malformed stored map.
    pub fn focus_map(&self) -> Result<ChannelMap, ProfileError> {
        let malformed = |key: &str, e: String| ProfileError::Malformed {
            path: PathBuf::from("profile.json"),
            problem: format!("maps.{key}: {e}"),
        };
        match &self.maps.smooth {
            Some(parts) => {
                let m =
                    SmoothMap::from_parts(parts).map_err(|e| malformed("smooth", e.to_string()))?;
                ChannelMap::smooth(m).map_err(|e| malformed("smooth", e.to_string()))
            }
            None => PiecewiseAffine::from_parts(self.maps.piecewise.clone())
                .map(ChannelMap::Piecewise)
                .map_err(|e| malformed("piecewise", e.to_string())),
        }
    }

    /// Write the profile to `dir` atomically (temporary sibling directory, then rename). With `force`, an
    /// existing profile at `dir` is replaced.
    ///
    /// # Errors
    /// I/O errors; `dir` exists without `force`.
    pub fn save(&self, dir: &Path, force: bool) -> Result<(), ProfileError> {
        if dir.exists() && !force {
            return Err(ProfileError::Exists(dir.to_path_buf()));
        }
        let parent = match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(io(&parent))?;
        let tmp = tempfile::Builder::new()
            .prefix(".ckm-profile-")
            .tempdir_in(&parent)
            .map_err(io(&parent))?;
        let t = tmp.path();
        let json = serde_json::to_string_pretty(self).map_err(|e| ProfileError::Malformed {
            path: t.join("profile.json"),
            problem: e.to_string(),
        })?;
        let w = |name: &str, bytes: &[u8]| -> Result<(), ProfileError> {
            let p = t.join(name);
            crate::util::write_atomic(&p, bytes).map_err(io(&p))
        };
        w("profile.json", json.as_bytes())?;
        for c in 0..self.psf_focus.len() {
            let p = t.join(format!("psf_focus_{}.tif", c + 1));
            crate::io::tiff::write_stack_f32(&p, std::slice::from_ref(&self.psf_focus[c]))
                .map_err(|e| ProfileError::Malformed {
                    path: p.clone(),
                    problem: e.to_string(),
                })?;
        }
        for c in 0..self.psf_stacks.len() {
            let p = t.join(format!("psf_stack_{}.tif", c + 1));
            crate::io::tiff::write_stack_f32(&p, &self.psf_stacks[c]).map_err(|e| {
                ProfileError::Malformed {
                    path: p.clone(),
                    problem: e.to_string(),
                }
            })?;
        }
        let maps =
            serde_json::to_string(&self.plane_maps).map_err(|e| ProfileError::Malformed {
                path: t.join("plane_maps.json"),
                problem: e.to_string(),
            })?;
        w("plane_maps.json", maps.as_bytes())?;
        let mut csv = String::from("bead,plane,z_nm,x1_px,y1_px,x2_px,y2_px\n");
        for &(b, k, x1, y1, x2, y2) in &self.fiducial_rows {
            let z = self.z_nm.get(k).copied().unwrap_or(f64::NAN);
            csv += &format!("{b},{k},{z},{x1:.4},{y1:.4},{x2:.4},{y2:.4}\n");
        }
        w("fiducials.csv", csv.as_bytes())?;
        if let Some(sp) = &self.spline {
            sp.save(t).map_err(|e| ProfileError::Malformed {
                path: t.join("psf_spline.json"),
                problem: e.to_string(),
            })?;
        }
        // Move into place. An existing profile is moved aside first and removed after the rename.
        let kept = tmp.keep();
        let backup = parent.join(format!(".ckm-profile-old-{}", std::process::id()));
        let had_old = dir.exists();
        if had_old {
            std::fs::rename(dir, &backup).map_err(io(dir))?;
        }
        if let Err(e) = std::fs::rename(&kept, dir) {
            if had_old {
                let _ = std::fs::rename(&backup, dir);
            }
            let _ = std::fs::remove_dir_all(&kept);
            return Err(ProfileError::Io {
                path: dir.to_path_buf(),
                source: e,
            });
        }
        if had_old {
            let _ = std::fs::remove_dir_all(&backup);
        }
        Ok(())
    }

    /// Read `profile.json` only (no PSF images): enough for `calibration show`.
    ///
    /// # Errors
    /// Missing or malformed file, other schema.
    pub fn load_summary(dir: &Path) -> Result<Profile, ProfileError> {
        let p = dir.join("profile.json");
        if !p.exists() {
            return Err(ProfileError::NotAProfile(dir.to_path_buf()));
        }
        let text = std::fs::read_to_string(&p).map_err(io(&p))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| ProfileError::Malformed {
                path: p.clone(),
                problem: e.to_string(),
            })?;
        let schema = v
            .get("schema")
            .and_then(|s| s.as_str())
            .unwrap_or("")
            .to_string();
        if schema != PROFILE_SCHEMA {
            return Err(ProfileError::Schema {
                path: dir.to_path_buf(),
                found: schema,
                expected: PROFILE_SCHEMA,
            });
        }
        serde_json::from_value(v).map_err(|e| ProfileError::Malformed {
            path: p,
            problem: e.to_string(),
        })
    }

    /// Load a whole profile (JSON, PSFs, plane maps).
    ///
    /// # Errors
    /// Missing or malformed files, other schema.
    pub fn load(dir: &Path) -> Result<Profile, ProfileError> {
        let mut prof = Self::load_summary(dir)?;
        let read = |name: String| -> Result<Vec<Array2<f32>>, ProfileError> {
            let p = dir.join(&name);
            crate::io::tiff::read_stack(&p).map_err(|e| ProfileError::Malformed {
                path: p,
                problem: e.to_string(),
            })
        };
        prof.psf_focus = Vec::new();
        prof.psf_stacks = Vec::new();
        for c in 0..2 {
            let mut f = read(format!("psf_focus_{}.tif", c + 1))?;
            if f.len() != 1
                || f[0].nrows() != prof.psf.window_px
                || f[0].ncols() != prof.psf.window_px
            {
                return Err(ProfileError::Malformed {
                    path: dir.join(format!("psf_focus_{}.tif", c + 1)),
                    problem: format!("expected one {0}×{0} plane", prof.psf.window_px),
                });
            }
            prof.psf_focus.push(f.remove(0));
            let stack = read(format!("psf_stack_{}.tif", c + 1))?;
            if stack.len() != prof.z_nm.len() {
                return Err(ProfileError::Malformed {
                    path: dir.join(format!("psf_stack_{}.tif", c + 1)),
                    problem: format!("{} planes, profile has {}", stack.len(), prof.z_nm.len()),
                });
            }
            prof.psf_stacks.push(stack);
        }
        let p = dir.join("plane_maps.json");
        let text = std::fs::read_to_string(&p).map_err(io(&p))?;
        prof.plane_maps = serde_json::from_str(&text).map_err(|e| ProfileError::Malformed {
            path: p,
            problem: e.to_string(),
        })?;
        // Validate the focus map now so that localisation does not fail later.
        prof.focus_map()?;
        // The stored spline, else one built from the stacks (photon split unknown: even).
        prof.spline = match crate::profile::spline::SplineModel::load(dir) {
            Ok(Some(s)) => Some(std::sync::Arc::new(s)),
            Ok(None) => crate::profile::spline::SplineModel::build(
                &prof.psf_stacks,
                &prof.z_nm,
                prof.psf.origin_px,
                0.5,
                crate::profile::spline::DEFAULT_Z_SMOOTH_NM,
            )
            .ok()
            .map(std::sync::Arc::new),
            Err(e) => {
                return Err(ProfileError::Malformed {
                    path: dir.join("psf_spline.json"),
                    problem: e.to_string(),
                })
            }
        };
        Ok(prof)
    }
}

#[cfg(test)]
mod tests {
    use super::IntensityScale;

    #[test]
    fn intensity_scale_interpolates_between_depths_and_holds_the_ends() {
        let t = IntensityScale {
            z_nm: vec![-1000.0, 0.0, 2000.0],
            per_photon: [vec![0.4, 0.5, 0.3], vec![0.2, 0.2, 0.6]],
        };
        assert!((t.at(0, -500.0) - 0.45).abs() < 1e-12);
        assert!((t.at(0, 1000.0) - 0.4).abs() < 1e-12);
        assert!((t.at(1, 1500.0) - 0.5).abs() < 1e-12);
        assert_eq!(t.at(0, 0.0), 0.5);
        assert_eq!(t.at(0, -5000.0), 0.4);
        assert_eq!(t.at(1, 9000.0), 0.6);
        assert_eq!(t.at(0, f64::NAN), 1.0);
        assert_eq!(IntensityScale::identity().at(1, 0.0), 1.0);
    }
}
