//! One localisation ([`Localization`], lengths in nm, photons in e⁻, frame 0-based) and a table of them
//! with free-form metadata ([`LocTable`]). Serde names are the column names of [`COLUMNS`].

use serde::{Deserialize, Deserializer, Serialize};
use serde_json::Value;

use super::Field;
#[cfg(doc)]
use super::{RowStatus, COLUMNS};

fn nan() -> f64 {
    f64::NAN
}

/// Deserialises a number, mapping JSON `null` to NaN (JSON cannot hold NaN; serde_json writes it as null).
fn f64_or_nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// One localisation. Lengths in nm, photons in e⁻; `frame` 0-based in memory.
///
/// Serde names are the short column names of [`COLUMNS`] (`"x"`, `"sigma1"`, ...); non-finite numbers
/// serialise as `null` and `null` deserialises as NaN; when deserialising, a missing `z` or `status` is 0 and
/// other missing optional fields are NaN (`frame`, `x`, `y` are required).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Localization {
    /// Frame index, 0-based (0 = first TIFF page; CSV files show it 1-based).
    pub frame: u32,
    /// x position (nm), reference-channel frame.
    #[serde(rename = "x", deserialize_with = "f64_or_nan")]
    pub x_nm: f64,
    /// y position (nm), reference-channel frame.
    #[serde(rename = "y", deserialize_with = "f64_or_nan")]
    pub y_nm: f64,
    /// z position (nm), calibration-stack axial frame.
    #[serde(rename = "z", default, deserialize_with = "f64_or_nan")]
    pub z_nm: f64,
    /// First fitted Gaussian width (nm).
    #[serde(rename = "sigma1", default = "nan", deserialize_with = "f64_or_nan")]
    pub sigma1_nm: f64,
    /// Second fitted Gaussian width (nm).
    #[serde(rename = "sigma2", default = "nan", deserialize_with = "f64_or_nan")]
    pub sigma2_nm: f64,
    /// Total photons over both channels (e⁻).
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub intensity: f64,
    /// Fitted background (e⁻/px, mean of the channels).
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub offset: f64,
    /// Background noise estimate (e⁻/px).
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub bkgstd: f64,
    /// Fit residual sum of squares (both channels).
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub chi2: f64,
    /// Lateral precision estimate √((σx²+σy²)/2) (nm).
    #[serde(
        rename = "uncertainty_xy",
        default = "nan",
        deserialize_with = "f64_or_nan"
    )]
    pub uncertainty_xy_nm: f64,
    /// Axial precision estimate (nm).
    #[serde(
        rename = "uncertainty_z",
        default = "nan",
        deserialize_with = "f64_or_nan"
    )]
    pub uncertainty_z_nm: f64,
    /// x precision estimate (nm).
    #[serde(
        rename = "uncertainty_x",
        default = "nan",
        deserialize_with = "f64_or_nan"
    )]
    pub uncertainty_x_nm: f64,
    /// y precision estimate (nm).
    #[serde(
        rename = "uncertainty_y",
        default = "nan",
        deserialize_with = "f64_or_nan"
    )]
    pub uncertainty_y_nm: f64,
    /// Signed disparity between the channels (nm).
    #[serde(rename = "disparity", default = "nan", deserialize_with = "f64_or_nan")]
    pub disparity_nm: f64,
    /// Row status code ([`RowStatus::code`]; 0 = converged). Kept as the number so that tables from other
    /// tools with codes CKM does not define still read.
    #[serde(default)]
    pub status: u8,
}

impl Localization {
    /// A localisation at (`x_nm`, `y_nm`, `z_nm`) in 0-based `frame`, status 0, every other field NaN.
    pub fn new(frame: u32, x_nm: f64, y_nm: f64, z_nm: f64) -> Self {
        Self {
            frame,
            x_nm,
            y_nm,
            z_nm,
            sigma1_nm: f64::NAN,
            sigma2_nm: f64::NAN,
            intensity: f64::NAN,
            offset: f64::NAN,
            bkgstd: f64::NAN,
            chi2: f64::NAN,
            uncertainty_xy_nm: f64::NAN,
            uncertainty_z_nm: f64::NAN,
            uncertainty_x_nm: f64::NAN,
            uncertainty_y_nm: f64::NAN,
            disparity_nm: f64::NAN,
            status: 0,
        }
    }

    /// The value of `field` in its column's unit (`frame` 0-based); `None` for [`Field::Id`].
    pub fn get(&self, field: Field) -> Option<f64> {
        Some(match field {
            Field::Id => return None,
            Field::Frame => f64::from(self.frame),
            Field::X => self.x_nm,
            Field::Y => self.y_nm,
            Field::Z => self.z_nm,
            Field::Sigma1 => self.sigma1_nm,
            Field::Sigma2 => self.sigma2_nm,
            Field::Intensity => self.intensity,
            Field::Offset => self.offset,
            Field::Bkgstd => self.bkgstd,
            Field::Chi2 => self.chi2,
            Field::UncertaintyXy => self.uncertainty_xy_nm,
            Field::UncertaintyZ => self.uncertainty_z_nm,
            Field::UncertaintyX => self.uncertainty_x_nm,
            Field::UncertaintyY => self.uncertainty_y_nm,
            Field::Disparity => self.disparity_nm,
            Field::Status => f64::from(self.status),
        })
    }

    /// Sets `field` from a value in its column's unit (`frame` 0-based); false (and nothing set) if an
    /// integer field is given a non-integer or out-of-range value. `id` is ignored.
    pub(super) fn set(&mut self, field: Field, v: f64) -> bool {
        let slot = match field {
            Field::Id => return true,
            Field::Frame => {
                return integer_in(v, f64::from(u32::MAX))
                    .map(|n| self.frame = n as u32)
                    .is_some()
            }
            Field::Status => {
                return integer_in(v, f64::from(u8::MAX))
                    .map(|n| self.status = n as u8)
                    .is_some()
            }
            Field::X => &mut self.x_nm,
            Field::Y => &mut self.y_nm,
            Field::Z => &mut self.z_nm,
            Field::Sigma1 => &mut self.sigma1_nm,
            Field::Sigma2 => &mut self.sigma2_nm,
            Field::Intensity => &mut self.intensity,
            Field::Offset => &mut self.offset,
            Field::Bkgstd => &mut self.bkgstd,
            Field::Chi2 => &mut self.chi2,
            Field::UncertaintyXy => &mut self.uncertainty_xy_nm,
            Field::UncertaintyZ => &mut self.uncertainty_z_nm,
            Field::UncertaintyX => &mut self.uncertainty_x_nm,
            Field::UncertaintyY => &mut self.uncertainty_y_nm,
            Field::Disparity => &mut self.disparity_nm,
        };
        *slot = v;
        true
    }
}

/// `v` as an integer if it is integral and in `0..=max`.
pub(super) fn integer_in(v: f64, max: f64) -> Option<u64> {
    (v.fract() == 0.0 && (0.0..=max).contains(&v)).then_some(v as u64)
}

/// A localisation table: rows plus free-form metadata (kept by JSON only; `{}` after reading CSV/NDJSON).
#[derive(Debug, Clone, PartialEq)]
pub struct LocTable {
    /// The localisations, in file order.
    pub rows: Vec<Localization>,
    /// Free-form metadata (provenance, parameters); a JSON object by convention.
    pub metadata: Value,
}

impl Default for LocTable {
    fn default() -> Self {
        Self {
            rows: Vec::new(),
            metadata: Value::Object(serde_json::Map::new()),
        }
    }
}

impl LocTable {
    /// A table of `rows` with empty metadata `{}`.
    pub fn new(rows: Vec<Localization>) -> Self {
        Self {
            rows,
            ..Self::default()
        }
    }
}
