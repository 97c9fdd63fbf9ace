//! The instrument description: parsing and validating `setup.json` (schema `ckm-setup/1`).
//!
//! Every CKM command that needs optics or camera facts reads one [`Setup`]. The file format is the
//! contract in `docs/conventions.md` ("The setup file"); `docs/setup.md` is the user-facing reference.
//!
//! ```json
//! {
//!   "schema": "ckm-setup/1",
//!   "pixel_size_nm": 162.5,
//!   "camera": { "offset_adu": 100.0, "sensitivity_e_per_adu": 0.5, "quantum_efficiency": 0.8,
//!               "read_noise_e": 1.5 },
//!   "optics": { "numerical_aperture": 0.5, "immersion_index": 1.0, "wavelength_nm": 532.0,
//!               "cubic_alpha_waves": 3.0, "cubic_angle_deg": 0.0 },
//!   "channels": [
//!     { "name": "minus", "region": "left",  "focus_offset_nm": -3850.0 },
//!     { "name": "plus",  "region": "right", "focus_offset_nm":  3850.0 }
//!   ]
//! }
//! ```
//!
//! # Required keys and defaults
//!
//! Keys that change the reported numbers (photon counts, positions, depths) are **required**; a
//! silent default there would produce plausible-looking but wrong results. Only keys whose neutral
//! value is the common case are optional:
//!
//! | key | required? | default | unit / range |
//! |---|---|---|---|
//! | `schema` | yes | – | exactly `"ckm-setup/1"` |
//! | `pixel_size_nm` | yes | – | nm (object side), finite, > 0 |
//! | `camera.offset_adu` | yes | – | ADU, finite, in `[0, 65535]` |
//! | `camera.sensitivity_e_per_adu` | yes | – | e⁻/ADU, finite, > 0 |
//! | `camera.quantum_efficiency` | no | `1.0` | in `(0, 1]` (simulation only) |
//! | `camera.read_noise_e` | no | `0.0` | e⁻ RMS, finite, ≥ 0 |
//! | `camera.variance_map` | no | none | path to a TIFF, ADU², full frame |
//! | `camera.offset_map` | no | none | path to a TIFF, ADU, full frame |
//! | `camera.em_excess_noise` | no | none (no EM gain) | excess-noise factor F², in `[1, 2]` |
//! | `optics.numerical_aperture` | yes | – | finite, > 0, < `immersion_index` |
//! | `optics.immersion_index` | yes | – | finite, ≥ 1 |
//! | `optics.wavelength_nm` | yes | – | emission wavelength in vacuum, nm, finite, > 0 |
//! | `optics.cubic_alpha_waves` | yes | – | waves at the pupil edge, finite, ≥ 0 |
//! | `optics.cubic_angle_deg` | no | `0.0` | degrees, finite |
//! | `optics.spherical_aberration_nm` | no | `0.0` | nm of wavefront, finite, \|value\| ≤ `wavelength_nm` |
//! | `channels` | yes | – | exactly 2 entries |
//! | `channels[i].name` | yes | – | non-empty, unique |
//! | `channels[i].region` | yes | – | `"left"`, `"right"`, `"top"`, `"bottom"` or `{"x","y","width","height"}` (px) |
//! | `channels[i].focus_offset_nm` | yes | – | nm (object side), finite; the two must differ |
//!
//! Unknown keys, duplicate keys and wrong types are errors. Relative map paths are resolved against
//! the directory of the setup file by [`Setup::load`].
//!
//! # Errors
//!
//! Every problem is reported as a [`SetupError`] that names the offending key as a dotted path
//! (`camera.offset_adu`, `channels[1].region`) and says what is wrong, e.g.
//! `setup.json: optics.numerical_aperture: must be smaller than optics.immersion_index (1), got 1.2`.
//!
//! Region checks that need the frame size (halves of an odd dimension, regions that do not fit in
//! the frame, different sizes, overlap) are done by [`Setup::channel_rects`]; everything that can
//! be checked without a frame is done by [`Setup::validate`].

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{self, Deserializer, MapAccess, Visitor};
use serde::ser::Serializer;
use serde::{Deserialize, Serialize};

use crate::util::geometry::Rect;

/// The schema string every `setup.json` must carry in its `schema` key.
pub const SCHEMA: &str = "ckm-setup/1";

/// Label used for the setup file in messages when it was not read from a named file.
const DEFAULT_FILE_LABEL: &str = "setup.json";

/// Key label for problems with the document as a whole.
const ROOT_KEY: &str = "(top level)";

/// Errors from reading, parsing or validating a setup file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SetupError {
    /// The setup file could not be read.
    #[error("cannot read setup file {}: {source}", path.display())]
    Io {
        /// The file that was being read.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid JSON or does not match the schema (missing key, wrong type, unknown key).
    #[error("{file}: {key}: {problem}")]
    Parse {
        /// The setup file (its path, or `setup.json` when parsed from a string).
        file: String,
        /// Dotted path of the offending key, e.g. `channels[1].region`.
        key: String,
        /// What is wrong with it.
        problem: String,
    },
    /// The file parses but a value is out of range or inconsistent with another.
    #[error("{file}: {key}: {problem}")]
    Invalid {
        /// The setup file (its path, or `setup.json` when parsed from a string).
        file: String,
        /// Dotted path of the offending key, e.g. `optics.numerical_aperture`.
        key: String,
        /// What is wrong with it.
        problem: String,
    },
}

impl SetupError {
    /// An [`SetupError::Invalid`] for `key` with the default file label.
    fn invalid(key: impl Into<String>, problem: impl Into<String>) -> Self {
        SetupError::Invalid {
            file: DEFAULT_FILE_LABEL.to_string(),
            key: key.into(),
            problem: problem.into(),
        }
    }

    /// An [`SetupError::Parse`] for `key` with the default file label.
    fn parse(key: impl Into<String>, problem: impl Into<String>) -> Self {
        SetupError::Parse {
            file: DEFAULT_FILE_LABEL.to_string(),
            key: key.into(),
            problem: problem.into(),
        }
    }

    /// The dotted key path this error is about (`None` for I/O errors).
    pub fn key(&self) -> Option<&str> {
        match self {
            SetupError::Parse { key, .. } | SetupError::Invalid { key, .. } => Some(key),
            SetupError::Io { .. } => None,
        }
    }

    /// Replace the file label used in the message (e.g. with the real path of the setup file).
    pub fn with_file(self, label: impl Into<String>) -> Self {
        match self {
            SetupError::Parse { key, problem, .. } => SetupError::Parse {
                file: label.into(),
                key,
                problem,
            },
            SetupError::Invalid { key, problem, .. } => SetupError::Invalid {
                file: label.into(),
                key,
                problem,
            },
            other => other,
        }
    }
}

/// The whole instrument description (`setup.json`, schema `ckm-setup/1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Setup {
    /// Schema identifier; must be [`SCHEMA`] (`"ckm-setup/1"`).
    pub schema: String,
    /// Camera pixel size projected into the sample plane (nm, object side).
    pub pixel_size_nm: f64,
    /// Camera conversion and noise facts.
    pub camera: CameraSpec,
    /// Objective and cubic phase mask.
    pub optics: Optics,
    /// The two biplane channels; the first one is the reference channel for reported x, y.
    pub channels: Vec<ChannelSpec>,
}

/// Camera conversion and noise facts (`setup.json` key `camera`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Dark offset (ADU) subtracted before converting to photoelectrons; required.
    pub offset_adu: f64,
    /// Conversion gain (photoelectrons per ADU, including any EM gain); required.
    pub sensitivity_e_per_adu: f64,
    /// Quantum efficiency in `(0, 1]` (used by the simulator only); default 1.0.
    #[serde(default = "default_quantum_efficiency")]
    pub quantum_efficiency: f64,
    /// RMS read noise (e⁻, input-referred); default 0.0; replaced per pixel by `variance_map`.
    #[serde(default)]
    pub read_noise_e: f64,
    /// Optional per-pixel sCMOS read-noise variance map (TIFF, ADU², full-frame size).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        serialize_with = "serialize_opt_path"
    )]
    pub variance_map: Option<PathBuf>,
    /// Optional per-pixel sCMOS offset map (TIFF, ADU, full-frame size); replaces `offset_adu`.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        serialize_with = "serialize_opt_path"
    )]
    pub offset_map: Option<PathBuf>,
    /// Optional EMCCD excess-noise factor F² (variance multiplier of the gain register, 1 to 2;
    /// 2 at high EM gain); `None` = no EM gain.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub em_excess_noise: Option<f64>,
}

/// Objective and cubic phase mask (`setup.json` key `optics`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Optics {
    /// Numerical aperture of the objective (dimensionless, < `immersion_index`).
    pub numerical_aperture: f64,
    /// Refractive index of the immersion medium (dimensionless, ≥ 1).
    pub immersion_index: f64,
    /// Emission wavelength in vacuum (nm).
    pub wavelength_nm: f64,
    /// Peak cubic phase at the pupil edge (waves): phase = 2π·α·(u³ + v³).
    pub cubic_alpha_waves: f64,
    /// Rotation of the cubic mask about the optical axis (degrees); default 0.
    #[serde(default)]
    pub cubic_angle_deg: f64,
    /// Primary spherical aberration of the objective (nm of wavefront, i.e. optical path difference); default 0.
    ///
    /// The coefficient `S` of the *un-normalised* Zernike polynomial `6ρ⁴ − 6ρ² + 1` (ρ = pupil radius
    /// normalised to the aperture): wavefront `W(ρ) = S·(6ρ⁴ − 6ρ² + 1)`, pupil phase `2π·W/λ`. Its rms over the
    /// pupil is `|S|/√5` (the Noll-normalised Z₁₁ coefficient is `S/√5`), its peak-to-valley `1.5·|S|`. A constant
    /// pupil aberration (the same at every depth; no depth-dependent index-mismatch model). Bounded by
    /// `|S| ≤ wavelength_nm`. Omitted from the JSON output when 0, so setups without it round-trip unchanged.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub spherical_aberration_nm: f64,
}

impl Optics {
    /// Rotation of the cubic mask about the optical axis (radians).
    pub fn cubic_angle_rad(&self) -> f64 {
        self.cubic_angle_deg.to_radians()
    }

    /// Primary spherical aberration in waves of the emission wavelength (`spherical_aberration_nm / wavelength_nm`),
    /// the Zernike `6ρ⁴ − 6ρ² + 1` coefficient [`crate::instrument::psf::PupilParams::spherical_waves`] takes.
    pub fn spherical_aberration_waves(&self) -> f64 {
        self.spherical_aberration_nm / self.wavelength_nm
    }
}

/// One biplane channel (`setup.json` key `channels[i]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelSpec {
    /// Channel name (non-empty, unique), e.g. `"minus"`.
    pub name: String,
    /// Where the channel lies in the camera frame.
    pub region: RegionSpec,
    /// Position of this channel's focal plane relative to the nominal focus (nm, object side).
    pub focus_offset_nm: f64,
}

/// Where a channel lies in the camera frame: a half of the frame or an explicit rectangle (px).
///
/// JSON: one of the strings `"left"`, `"right"`, `"top"`, `"bottom"`, or an object
/// `{"x": .., "y": .., "width": .., "height": ..}` in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RegionSpec {
    /// Columns `0..W/2`, all rows.
    Left,
    /// Columns `W/2..W`, all rows.
    Right,
    /// Rows `0..H/2`, all columns.
    Top,
    /// Rows `H/2..H`, all columns.
    Bottom,
    /// An explicit rectangle (px).
    Rect(Rect),
}

impl RegionSpec {
    /// The JSON name of a half (`None` for an explicit rectangle).
    pub fn half_name(&self) -> Option<&'static str> {
        match self {
            RegionSpec::Left => Some("left"),
            RegionSpec::Right => Some("right"),
            RegionSpec::Top => Some("top"),
            RegionSpec::Bottom => Some("bottom"),
            RegionSpec::Rect(_) => None,
        }
    }

    /// Resolve to a rectangle in a `frame_width × frame_height` frame (px); `key` names the region
    /// in errors.
    ///
    /// # Errors
    /// A half of an odd (or zero) frame dimension; a rectangle that does not fit in the frame.
    pub fn resolve(
        &self,
        frame_width: usize,
        frame_height: usize,
        key: &str,
    ) -> Result<Rect, SetupError> {
        let even = |dim: usize, what: &str| -> Result<usize, SetupError> {
            if dim == 0 || !dim.is_multiple_of(2) {
                Err(SetupError::invalid(
                    key,
                    format!(
                        "\"{}\" needs an even, non-zero frame {what}, got a {frame_width}×{frame_height} px frame (width×height)",
                        self.half_name().unwrap_or("?"),
                    ),
                ))
            } else {
                Ok(dim / 2)
            }
        };
        let rect = match self {
            RegionSpec::Left => Rect {
                x: 0,
                y: 0,
                width: even(frame_width, "width")?,
                height: frame_height,
            },
            RegionSpec::Right => {
                let half = even(frame_width, "width")?;
                Rect {
                    x: half,
                    y: 0,
                    width: half,
                    height: frame_height,
                }
            }
            RegionSpec::Top => Rect {
                x: 0,
                y: 0,
                width: frame_width,
                height: even(frame_height, "height")?,
            },
            RegionSpec::Bottom => {
                let half = even(frame_height, "height")?;
                Rect {
                    x: 0,
                    y: half,
                    width: frame_width,
                    height: half,
                }
            }
            RegionSpec::Rect(r) => *r,
        };
        if rect.width == 0 || rect.height == 0 {
            return Err(SetupError::invalid(
                key,
                format!(
                    "region is empty ({}×{} px) in a {frame_width}×{frame_height} px frame",
                    rect.width, rect.height
                ),
            ));
        }
        let fits = rect
            .x
            .checked_add(rect.width)
            .is_some_and(|e| e <= frame_width)
            && rect
                .y
                .checked_add(rect.height)
                .is_some_and(|e| e <= frame_height);
        if !fits {
            return Err(SetupError::invalid(
                key,
                format!(
                    "region {} does not fit in the {frame_width}×{frame_height} px frame (width×height)",
                    describe_rect(&rect)
                ),
            ));
        }
        Ok(rect)
    }
}

/// `x=.., y=.., width×height px` description of a rectangle for messages.
fn describe_rect(r: &Rect) -> String {
    format!(
        "{{x: {}, y: {}, width: {}, height: {}}}",
        r.x, r.y, r.width, r.height
    )
}

/// JSON form of an explicit rectangle region; strict about unknown keys (unlike [`Rect`]).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RectJson {
    x: usize,
    y: usize,
    width: usize,
    height: usize,
}

impl Serialize for RegionSpec {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            RegionSpec::Rect(r) => r.serialize(serializer),
            half => serializer.serialize_str(half.half_name().unwrap_or("?")),
        }
    }
}

impl<'de> Deserialize<'de> for RegionSpec {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct RegionVisitor;

        impl<'de> Visitor<'de> for RegionVisitor {
            type Value = RegionSpec;

            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(
                    "\"left\", \"right\", \"top\", \"bottom\" or {\"x\", \"y\", \"width\", \"height\"} in pixels",
                )
            }

            fn visit_str<E: de::Error>(self, v: &str) -> Result<RegionSpec, E> {
                match v {
                    "left" => Ok(RegionSpec::Left),
                    "right" => Ok(RegionSpec::Right),
                    "top" => Ok(RegionSpec::Top),
                    "bottom" => Ok(RegionSpec::Bottom),
                    other => Err(E::invalid_value(de::Unexpected::Str(other), &self)),
                }
            }

            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<RegionSpec, A::Error> {
                let r = RectJson::deserialize(de::value::MapAccessDeserializer::new(map))?;
                Ok(RegionSpec::Rect(Rect {
                    x: r.x,
                    y: r.y,
                    width: r.width,
                    height: r.height,
                }))
            }
        }

        deserializer.deserialize_any(RegionVisitor)
    }
}

fn default_quantum_efficiency() -> f64 {
    1.0
}

/// `skip_serializing_if` for optional numeric keys whose default is 0.
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// Serialise an optional path as a string (lossy for non-UTF-8 paths, so serialisation never fails).
fn serialize_opt_path<S: Serializer>(p: &Option<PathBuf>, s: S) -> Result<S::Ok, S::Error> {
    match p {
        Some(p) => s.serialize_str(&p.to_string_lossy()),
        None => s.serialize_none(),
    }
}

/// `Err(Invalid)` for `key` unless `ok`; `problem` is only formatted on failure.
fn check(ok: bool, key: &str, problem: impl FnOnce() -> String) -> Result<(), SetupError> {
    if ok {
        Ok(())
    } else {
        Err(SetupError::invalid(key, problem()))
    }
}

impl CameraSpec {
    /// Check every camera value is in range; keys in errors are prefixed `camera.`.
    ///
    /// # Errors
    /// [`SetupError::Invalid`] naming the first offending key.
    pub fn validate(&self) -> Result<(), SetupError> {
        let v = self.offset_adu;
        check(
            v.is_finite() && (0.0..=65535.0).contains(&v),
            "camera.offset_adu",
            || format!("must be a finite number in [0, 65535] ADU, got {v}"),
        )?;
        let v = self.sensitivity_e_per_adu;
        check(
            v.is_finite() && v > 0.0,
            "camera.sensitivity_e_per_adu",
            || format!("must be a finite number > 0 e⁻/ADU, got {v}"),
        )?;
        let v = self.quantum_efficiency;
        check(
            v.is_finite() && v > 0.0 && v <= 1.0,
            "camera.quantum_efficiency",
            || format!("must be in (0, 1], got {v}"),
        )?;
        let v = self.read_noise_e;
        check(v.is_finite() && v >= 0.0, "camera.read_noise_e", || {
            format!("must be a finite number ≥ 0 e⁻, got {v}")
        })?;
        for (key, p) in [
            ("camera.variance_map", &self.variance_map),
            ("camera.offset_map", &self.offset_map),
        ] {
            if let Some(p) = p {
                check(!p.as_os_str().is_empty(), key, || {
                    "must be a non-empty path to a TIFF file".to_string()
                })?;
            }
        }
        if let Some(v) = self.em_excess_noise {
            check(
                v.is_finite() && (1.0..=2.0).contains(&v),
                "camera.em_excess_noise",
                || {
                    format!(
                        "must be an excess-noise factor F² in [1, 2] (2 at high EM gain), got {v}"
                    )
                },
            )?;
        }
        Ok(())
    }
}

impl Optics {
    /// Check every optics value is in range; keys in errors are prefixed `optics.`.
    ///
    /// # Errors
    /// [`SetupError::Invalid`] naming the first offending key.
    pub fn validate(&self) -> Result<(), SetupError> {
        let n = self.immersion_index;
        check(n.is_finite() && n >= 1.0, "optics.immersion_index", || {
            format!("must be a finite refractive index ≥ 1, got {n}")
        })?;
        let na = self.numerical_aperture;
        check(
            na.is_finite() && na > 0.0,
            "optics.numerical_aperture",
            || format!("must be a finite number > 0, got {na}"),
        )?;
        check(na < n, "optics.numerical_aperture", || {
            format!("must be smaller than optics.immersion_index ({n}), got {na}")
        })?;
        let v = self.wavelength_nm;
        check(v.is_finite() && v > 0.0, "optics.wavelength_nm", || {
            format!("must be a finite number > 0 nm, got {v}")
        })?;
        let v = self.cubic_alpha_waves;
        check(
            v.is_finite() && v >= 0.0,
            "optics.cubic_alpha_waves",
            || format!("must be a finite number ≥ 0 waves, got {v}"),
        )?;
        let v = self.cubic_angle_deg;
        check(v.is_finite(), "optics.cubic_angle_deg", || {
            format!("must be a finite angle in degrees, got {v}")
        })?;
        let v = self.spherical_aberration_nm;
        let lambda = self.wavelength_nm;
        check(
            v.is_finite() && v.abs() <= lambda,
            "optics.spherical_aberration_nm",
            || {
                format!(
                    "must be a finite Zernike (6ρ⁴ − 6ρ² + 1) coefficient in nm of wavefront with \
                     |value| ≤ optics.wavelength_nm ({lambda}), got {v}"
                )
            },
        )?;
        Ok(())
    }
}

impl Setup {
    /// Parse and validate a setup from JSON text.
    ///
    /// # Errors
    /// [`SetupError::Parse`] for invalid JSON, missing keys, wrong types and unknown keys;
    /// [`SetupError::Invalid`] for out-of-range or inconsistent values (see [`Setup::validate`]).
    pub fn from_json_str(text: &str) -> Result<Setup, SetupError> {
        // First as a generic JSON tree: a wrong or missing schema explains everything else, and
        // serde would otherwise accept a struct written as an array of its values.
        if let Ok(value) = serde_json::from_str::<serde_json::Value>(text) {
            schema_error_in(&value)?;
            shape_error_in(&value)?;
        }
        // Then typed, straight from the text: keeps line numbers and rejects duplicate keys.
        let mut de = serde_json::Deserializer::from_str(text);
        let setup: Setup = serde_path_to_error::deserialize(&mut de).map_err(path_error)?;
        de.end()
            .map_err(|e| SetupError::parse(ROOT_KEY, json_problem(&e)))?;
        setup.validate()?;
        Ok(setup)
    }

    /// Read, parse and validate a setup file; relative `camera.variance_map` / `camera.offset_map`
    /// paths are resolved against the directory that contains the setup file.
    ///
    /// # Errors
    /// [`SetupError::Io`] if the file cannot be read, otherwise as [`Setup::from_json_str`] (with
    /// the file's path in the message).
    pub fn load(path: &Path) -> Result<Setup, SetupError> {
        let text = std::fs::read_to_string(path).map_err(|source| SetupError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut setup =
            Setup::from_json_str(&text).map_err(|e| e.with_file(path.display().to_string()))?;
        let dir = path.parent().unwrap_or_else(|| Path::new(""));
        for p in [&mut setup.camera.variance_map, &mut setup.camera.offset_map]
            .into_iter()
            .flatten()
        {
            if p.is_relative() {
                *p = dir.join(&*p);
            }
        }
        Ok(setup)
    }

    /// Check every value is in range and consistent (everything that does not need the frame size).
    ///
    /// # Errors
    /// [`SetupError::Invalid`] naming the first offending key.
    pub fn validate(&self) -> Result<(), SetupError> {
        check(self.schema == SCHEMA, "schema", || {
            format!("must be \"{SCHEMA}\", got \"{}\"", self.schema)
        })?;
        let p = self.pixel_size_nm;
        check(p.is_finite() && p > 0.0, "pixel_size_nm", || {
            format!("must be a finite number > 0 nm, got {p}")
        })?;
        self.camera.validate()?;
        self.optics.validate()?;
        check(self.channels.len() == 2, "channels", || {
            format!(
                "must list exactly 2 channels (biplane pair), got {}",
                self.channels.len()
            )
        })?;
        for (i, ch) in self.channels.iter().enumerate() {
            check(
                !ch.name.trim().is_empty(),
                &format!("channels[{i}].name"),
                || "must be a non-empty name".to_string(),
            )?;
            let f = ch.focus_offset_nm;
            check(
                f.is_finite(),
                &format!("channels[{i}].focus_offset_nm"),
                || format!("must be a finite number in nm, got {f}"),
            )?;
            if let RegionSpec::Rect(r) = &ch.region {
                let key = format!("channels[{i}].region");
                check(r.width > 0 && r.height > 0, &key, || {
                    format!(
                        "must have width and height > 0 px, got {}",
                        describe_rect(r)
                    )
                })?;
                check(
                    r.x.checked_add(r.width).is_some() && r.y.checked_add(r.height).is_some(),
                    &key,
                    || format!("is too large: {}", describe_rect(r)),
                )?;
            }
        }
        let (a, b) = (&self.channels[0], &self.channels[1]);
        check(a.name != b.name, "channels[1].name", || {
            format!(
                "duplicate channel name \"{}\" (also channels[0].name)",
                b.name
            )
        })?;
        check(
            a.focus_offset_nm != b.focus_offset_nm,
            "channels[1].focus_offset_nm",
            || {
                format!(
                    "must differ from channels[0].focus_offset_nm (both {} nm): a biplane pair needs two focal planes",
                    b.focus_offset_nm
                )
            },
        )?;
        static_region_check(&a.region, &b.region)
    }

    /// Resolve both channel regions in a `frame_width × frame_height` frame (px), in channel order.
    ///
    /// # Errors
    /// [`SetupError::Invalid`] naming `channels[i].region` if a half of an odd dimension is asked
    /// for, a region does not fit in the frame, the two regions differ in size, or they overlap.
    pub fn channel_rects(
        &self,
        frame_width: usize,
        frame_height: usize,
    ) -> Result<[Rect; 2], SetupError> {
        check(self.channels.len() == 2, "channels", || {
            format!(
                "must list exactly 2 channels (biplane pair), got {}",
                self.channels.len()
            )
        })?;
        let r0 =
            self.channels[0]
                .region
                .resolve(frame_width, frame_height, "channels[0].region")?;
        let r1 =
            self.channels[1]
                .region
                .resolve(frame_width, frame_height, "channels[1].region")?;
        check(
            r0.width == r1.width && r0.height == r1.height,
            "channels[1].region",
            || {
                format!(
                    "must be the same size as channels[0].region ({}×{} px), got {}×{} px (width×height)",
                    r0.width, r0.height, r1.width, r1.height
                )
            },
        )?;
        check(!r0.overlaps(&r1), "channels[1].region", || {
            format!(
                "{} overlaps channels[0].region {}",
                describe_rect(&r1),
                describe_rect(&r0)
            )
        })?;
        Ok([r0, r1])
    }

    /// Pretty-printed JSON (2-space indent) that [`Setup::from_json_str`] reads back unchanged.
    pub fn to_json_pretty(&self) -> String {
        // Infallible: every field is a string, number, array or struct; paths are written lossily
        // and serde_json writes non-finite numbers as `null` instead of failing.
        serde_json::to_string_pretty(self).expect("Setup serialisation cannot fail")
    }

    /// The example setup of `docs/conventions.md`: 162.5 nm pixels, NA 0.5 in air, 532 nm, α = 3 waves,
    /// channels `minus` (left, −3850 nm) and `plus` (right, +3850 nm).
    pub fn demo() -> Setup {
        Setup {
            schema: SCHEMA.to_string(),
            pixel_size_nm: 162.5,
            camera: CameraSpec {
                offset_adu: 100.0,
                sensitivity_e_per_adu: 0.5,
                quantum_efficiency: 0.8,
                read_noise_e: 1.5,
                variance_map: None,
                offset_map: None,
                em_excess_noise: None,
            },
            optics: Optics {
                numerical_aperture: 0.5,
                immersion_index: 1.0,
                wavelength_nm: 532.0,
                cubic_alpha_waves: 3.0,
                cubic_angle_deg: 0.0,
                spherical_aberration_nm: 0.0,
            },
            channels: vec![
                ChannelSpec {
                    name: "minus".to_string(),
                    region: RegionSpec::Left,
                    focus_offset_nm: -3850.0,
                },
                ChannelSpec {
                    name: "plus".to_string(),
                    region: RegionSpec::Right,
                    focus_offset_nm: 3850.0,
                },
            ],
        }
    }

    /// The reference channel (the first listed), whose frame reported x, y are in.
    ///
    /// # Panics
    /// Never on a validated setup (which has exactly two channels); panics if `channels` is empty.
    pub fn reference_channel(&self) -> &ChannelSpec {
        &self.channels[0]
    }
}

/// Checks of the two regions that hold for any frame size.
fn static_region_check(a: &RegionSpec, b: &RegionSpec) -> Result<(), SetupError> {
    use RegionSpec::*;
    let key = "channels[1].region";
    match (a, b) {
        (Rect(ra), Rect(rb)) => {
            check(ra.width == rb.width && ra.height == rb.height, key, || {
                format!(
                        "must be the same size as channels[0].region ({}×{} px), got {}×{} px (width×height)",
                        ra.width, ra.height, rb.width, rb.height
                    )
            })?;
            check(!ra.overlaps(rb), key, || {
                format!(
                    "{} overlaps channels[0].region {}",
                    describe_rect(rb),
                    describe_rect(ra)
                )
            })
        }
        (Rect(_), _) | (_, Rect(_)) => Ok(()),
        (Left, Right) | (Right, Left) | (Top, Bottom) | (Bottom, Top) => Ok(()),
        (ha, hb) => {
            let (na, nb) = (ha.half_name().unwrap_or("?"), hb.half_name().unwrap_or("?"));
            Err(SetupError::invalid(
                key,
                if na == nb {
                    format!("\"{nb}\" overlaps channels[0].region (also \"{na}\")")
                } else {
                    format!(
                        "\"{nb}\" does not pair with channels[0].region \"{na}\": halves must be \"left\"/\"right\" or \"top\"/\"bottom\" (they would overlap and differ in size)"
                    )
                },
            ))
        }
    }
}

/// If `value` is a JSON object whose `schema` is missing or wrong, the corresponding error.
fn schema_error_in(value: &serde_json::Value) -> Result<(), SetupError> {
    let serde_json::Value::Object(map) = value else {
        return Ok(());
    };
    match map.get("schema") {
        None => Err(SetupError::parse(
            "schema",
            format!("missing required key (must be \"{SCHEMA}\")"),
        )),
        Some(serde_json::Value::String(s)) if s == SCHEMA => Ok(()),
        Some(serde_json::Value::String(s)) => Err(SetupError::invalid(
            "schema",
            format!("must be \"{SCHEMA}\", got \"{s}\""),
        )),
        Some(_) => Ok(()), // wrong type: the serde error says so
    }
}

/// JSON type name of a value, for messages.
fn json_type_name(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// Error if a position that holds a struct (the document, `camera`, `optics`, `channels[i]`) is
/// an array: serde's derived structs would silently accept their values in declaration order.
fn shape_error_in(value: &serde_json::Value) -> Result<(), SetupError> {
    let not_object = |key: &str, v: &serde_json::Value| {
        SetupError::parse(
            key,
            format!("wrong type: got {}, expected an object", json_type_name(v)),
        )
    };
    let serde_json::Value::Object(map) = value else {
        return Err(not_object(ROOT_KEY, value));
    };
    for key in ["camera", "optics"] {
        if let Some(v @ serde_json::Value::Array(_)) = map.get(key) {
            return Err(not_object(key, v));
        }
    }
    if let Some(serde_json::Value::Array(channels)) = map.get("channels") {
        for (i, ch) in channels.iter().enumerate() {
            if ch.is_array() {
                return Err(not_object(&format!("channels[{i}]"), ch));
            }
        }
    }
    Ok(())
}

/// serde_json's message without its ` at line L column C` suffix, plus the location in words.
fn json_problem(e: &serde_json::Error) -> String {
    let full = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    let msg = full.strip_suffix(&suffix).unwrap_or(&full).to_string();
    if e.line() == 0 {
        return msg;
    }
    let msg = match e.classify() {
        serde_json::error::Category::Syntax | serde_json::error::Category::Eof => {
            format!("invalid JSON: {msg}")
        }
        _ => msg,
    };
    format!("{msg} (line {}, column {})", e.line(), e.column())
}

/// The text between the first pair of backticks in `s`.
fn backticked(s: &str) -> Option<&str> {
    let start = s.find('`')? + 1;
    let len = s[start..].find('`')?;
    Some(&s[start..start + len])
}

/// Turn a path-tracked serde error into a [`SetupError::Parse`] naming the key.
fn path_error(err: serde_path_to_error::Error<serde_json::Error>) -> SetupError {
    let mut key = String::new();
    for seg in err.path().iter() {
        match seg {
            serde_path_to_error::Segment::Seq { index } => key.push_str(&format!("[{index}]")),
            serde_path_to_error::Segment::Map { key: k } => {
                if !key.is_empty() {
                    key.push('.');
                }
                key.push_str(k);
            }
            serde_path_to_error::Segment::Enum { variant } => {
                if !key.is_empty() {
                    key.push('.');
                }
                key.push_str(variant);
            }
            serde_path_to_error::Segment::Unknown => {
                if !key.is_empty() {
                    key.push('.');
                }
                key.push('?');
            }
        }
    }
    let inner = err.inner();
    let problem = json_problem(inner);
    let mut push_key = |name: &str| {
        // serde_path_to_error may or may not already include the key in the path.
        if !(key == name || key.ends_with(&format!(".{name}"))) {
            if !key.is_empty() {
                key.push('.');
            }
            key.push_str(name);
        }
    };
    let problem = if let Some(rest) = problem.strip_prefix("missing field ") {
        let name = backticked(rest).unwrap_or("?").to_string();
        push_key(&name);
        let loc = rest.find(" (line").map(|i| &rest[i..]).unwrap_or("");
        format!("missing required key{loc}")
    } else if let Some(rest) = problem.strip_prefix("unknown field ") {
        let name = backticked(rest).unwrap_or("?").to_string();
        push_key(&name);
        let detail = rest.split_once(", ").map(|x| x.1).unwrap_or("");
        format!("unknown key; {detail}")
    } else if let Some(rest) = problem.strip_prefix("duplicate field ") {
        let name = backticked(rest).unwrap_or("?").to_string();
        push_key(&name);
        let loc = rest.find(" (line").map(|i| &rest[i..]).unwrap_or("");
        format!("duplicate key{loc}")
    } else if let Some(rest) = problem.strip_prefix("invalid type: ") {
        format!("wrong type: got {rest}")
    } else if let Some(rest) = problem.strip_prefix("invalid value: ") {
        format!("invalid value: got {rest}")
    } else {
        problem
    };
    // Plain-language names for the Rust types serde mentions.
    let problem = problem
        .replace("expected usize", "expected a whole number ≥ 0")
        .replace("expected f64", "expected a number")
        .replace("expected a sequence", "expected an array");
    if key.is_empty() {
        key.push_str(ROOT_KEY);
    }
    SetupError::parse(key, problem)
}

#[cfg(test)]
mod tests;
