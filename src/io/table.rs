//! The localisation table: one row type, one column list, three file formats (CSV, JSON, NDJSON), and the
//! simulator's ground-truth file.
//!
//! # Columns
//! [`COLUMNS`] is the single list of columns, in file order, with each column's short `name` (JSON / NDJSON key,
//! Python DataFrame column), its ThunderSTORM CSV `header` text (exactly as in `CONVENTIONS.md`, e.g.
//! `"x [nm]"`) and its `unit` (`"nm"`, `"e-"`, `"e-/px"`, or `""` for dimensionless). Every writer and reader
//! here is driven by that list, and so should the OpenAPI schema and the clients be.
//!
//! # Formats
//! - **CSV** (ThunderSTORM): one header line of double-quoted headers `"id","frame","x [nm]",...,"status"`,
//!   comma separated, `.` decimal point, one localisation per line. `id` is the 1-based row number and
//!   **`frame` is 1-based** (frame 1 = first TIFF page). Numbers are printed in Rust's shortest round-trip
//!   representation (never an exponent), so reading a written file gives back the same `f64` bits (up to
//!   the sign of zero). Non-finite values are written `NaN`, `Infinity`, `-Infinity` (what Java/ThunderSTORM
//!   parse).
//! - **JSON**: `{"columns": [names...], "units": {name: unit}, "rows": [[...], ...], "metadata": {...}}`, one
//!   row per line, values in the order of `columns`; `id` 1-based, **`frame` 0-based**; non-finite numbers
//!   are written as `null` and read back as NaN (JSON has no NaN; the sign of an infinity is lost).
//!   Numbers are printed the same way as in CSV, but serde_json's default float parser is not correctly
//!   rounded, so a JSON / NDJSON round trip is exact only to within 1 ulp (relative 2·10⁻¹⁶).
//! - **NDJSON**: one JSON object per line, `{"id":1,"frame":0,"x":...,"status":0}`, keys = column names,
//!   **`frame` 0-based**, `null` for non-finite numbers. No metadata (it is dropped when writing NDJSON).
//!
//! # Reading
//! Readers are tolerant of column order and of extra columns (ignored), so files written by ThunderSTORM
//! itself load:
//! - headers may be quoted or not, and may be either the CSV header (`x [nm]`), a bare column name (`x`,
//!   meaning the column's own unit) or a name with another supported unit: lengths in `nm`, `um`/`µm`
//!   (converted to nm), photon columns in `photon`/`photons`/`e-`; any other unit (e.g. `x [px]`,
//!   `intensity [ADU]`) is an error rather than a silent mis-scaling;
//! - ThunderSTORM's 2D names are accepted: `sigma [nm]` fills both `sigma1` and `sigma2`, `uncertainty [nm]`
//!   fills `uncertainty_xy`;
//! - `frame`, `x` and `y` are required; a missing `z` column means z = 0 (2D data lies in the reference
//!   focal plane), a missing `status` means 0, every other missing column is NaN. The `id` column is not
//!   kept: ids are regenerated as row numbers when writing;
//! - an empty CSV field or a JSON `null` is NaN in a float column and an error in `frame` / `status`;
//! - blank lines are skipped, a UTF-8 byte-order mark and CRLF line ends are accepted;
//! - errors name the line (CSV, NDJSON) or the row (JSON), the column and the offending text.
//!
//! # Truth files
//! `truth.csv` ([`TruthRow`], [`write_truth_csv`], [`read_truth_csv`]): header
//! `frame,x_nm,y_nm,z_nm,photons,background`, frame 1-based in the file and 0-based in memory.
//!
//! All file writes are atomic ([`write_atomic`]): a temporary file in the target's directory is written,
//! synced and renamed over the target, so readers never see a half-written table.

use std::collections::BTreeMap;
use std::fmt::{self, Write as _};
use std::io::{self, BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::de::{self, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};
use serde_json::Value;

/// Which quantity a column holds (decides which units are accepted when reading).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Quantity {
    /// An integer index or code (id, frame, status), dimensionless.
    Index,
    /// A length in nm (object side).
    Length,
    /// A photon count in e⁻.
    Photons,
    /// A photon count per pixel in e⁻/px.
    PhotonsPerPixel,
    /// A dimensionless real number.
    Unitless,
}

/// Identifies one column of the localisation table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Field {
    /// 1-based row id (not stored in [`Localization`]).
    Id,
    /// Frame number ([`Localization::frame`]).
    Frame,
    /// x position in nm.
    X,
    /// y position in nm.
    Y,
    /// z position in nm.
    Z,
    /// First fitted Gaussian width in nm.
    Sigma1,
    /// Second fitted Gaussian width in nm.
    Sigma2,
    /// Total photons (both channels) in e⁻.
    Intensity,
    /// Fitted background in e⁻/px.
    Offset,
    /// Background noise in e⁻/px.
    Bkgstd,
    /// Fit residual sum of squares.
    Chi2,
    /// Lateral precision estimate in nm.
    UncertaintyXy,
    /// Axial precision estimate in nm.
    UncertaintyZ,
    /// x precision estimate in nm.
    UncertaintyX,
    /// y precision estimate in nm.
    UncertaintyY,
    /// Signed inter-channel disparity in nm.
    Disparity,
    /// Fit status code.
    Status,
}

/// One column of the localisation table: its key, names and unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Column {
    /// Which field this column holds.
    pub field: Field,
    /// Short name: JSON / NDJSON key and DataFrame column (e.g. `"x"`).
    pub name: &'static str,
    /// ThunderSTORM CSV header text, without the quotes (e.g. `"x [nm]"`).
    pub header: &'static str,
    /// Unit of the values: `"nm"`, `"e-"`, `"e-/px"` or `""` (dimensionless).
    pub unit: &'static str,
    /// What kind of quantity the column holds.
    pub quantity: Quantity,
    /// One-line meaning (for docs, schemas and `--help`).
    pub description: &'static str,
}

const fn col(
    field: Field,
    name: &'static str,
    header: &'static str,
    unit: &'static str,
    quantity: Quantity,
    description: &'static str,
) -> Column {
    Column {
        field,
        name,
        header,
        unit,
        quantity,
        description,
    }
}

/// The columns of the localisation table, in file order (see `CONVENTIONS.md`).
pub const COLUMNS: &[Column] = &[
    col(Field::Id, "id", "id", "", Quantity::Index, "1-based row id"),
    col(
        Field::Frame,
        "frame",
        "frame",
        "",
        Quantity::Index,
        "frame number: 1-based in CSV, 0-based in JSON and NDJSON",
    ),
    col(
        Field::X,
        "x",
        "x [nm]",
        "nm",
        Quantity::Length,
        "x position in the reference channel",
    ),
    col(
        Field::Y,
        "y",
        "y [nm]",
        "nm",
        Quantity::Length,
        "y position in the reference channel",
    ),
    col(
        Field::Z,
        "z",
        "z [nm]",
        "nm",
        Quantity::Length,
        "z position in the calibration-stack axial frame",
    ),
    col(
        Field::Sigma1,
        "sigma1",
        "sigma1 [nm]",
        "nm",
        Quantity::Length,
        "first fitted Gaussian width (reference channel)",
    ),
    col(
        Field::Sigma2,
        "sigma2",
        "sigma2 [nm]",
        "nm",
        Quantity::Length,
        "second fitted Gaussian width (reference channel)",
    ),
    col(
        Field::Intensity,
        "intensity",
        "intensity [photon]",
        "e-",
        Quantity::Photons,
        "total photons, both channels",
    ),
    col(
        Field::Offset,
        "offset",
        "offset [photon]",
        "e-/px",
        Quantity::PhotonsPerPixel,
        "fitted background per pixel (mean of channels)",
    ),
    col(
        Field::Bkgstd,
        "bkgstd",
        "bkgstd [photon]",
        "e-/px",
        Quantity::PhotonsPerPixel,
        "background noise estimate",
    ),
    col(
        Field::Chi2,
        "chi2",
        "chi2",
        "",
        Quantity::Unitless,
        "fit residual sum of squares (both channels)",
    ),
    col(
        Field::UncertaintyXy,
        "uncertainty_xy",
        "uncertainty_xy [nm]",
        "nm",
        Quantity::Length,
        "lateral precision estimate, sqrt((sx^2+sy^2)/2)",
    ),
    col(
        Field::UncertaintyZ,
        "uncertainty_z",
        "uncertainty_z [nm]",
        "nm",
        Quantity::Length,
        "axial precision estimate",
    ),
    col(
        Field::UncertaintyX,
        "uncertainty_x",
        "uncertainty_x [nm]",
        "nm",
        Quantity::Length,
        "x precision estimate",
    ),
    col(
        Field::UncertaintyY,
        "uncertainty_y",
        "uncertainty_y [nm]",
        "nm",
        Quantity::Length,
        "y precision estimate",
    ),
    col(
        Field::Disparity,
        "disparity",
        "disparity [nm]",
        "nm",
        Quantity::Length,
        "signed disparity between the channels",
    ),
    col(
        Field::Status,
        "status",
        "status",
        "",
        Quantity::Index,
        "fit status code (0 = converged)",
    ),
];

/// The column description for a short column name (`"x"`), if it is one of [`COLUMNS`].
pub fn column(name: &str) -> Option<&'static Column> {
    COLUMNS.iter().find(|c| c.name == name)
}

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

/// The `status` column's codes: what happened to one localisation. Codes 0–4 are the fitter's outcome
/// (the fitters' status codes, same numbers), 5–8 what the pipeline did after the fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
#[non_exhaustive]
pub enum RowStatus {
    /// The fit met its tolerance (code 0).
    Converged = 0,
    /// A fit hit the iteration limit (code 1).
    MaxIterations = 1,
    /// The fit's Hessian / Fisher matrix was not invertible (code 2).
    Singular = 2,
    /// The fitted position left its window (code 3).
    OutOfWindow = 3,
    /// The fit's input was invalid (code 4).
    InvalidInput = 4,
    /// z was clamped to the calibrated range (code 5).
    ZClamped = 5,
    /// Outside the channel map's triangulation; the global affine map was used (code 6).
    OutsideMap = 6,
    /// The spline MLE's goodness-of-fit flag: deviance or PSF-scale score out of bounds (code 7).
    ModelFlag = 7,
    /// The spline MLE failed; the Gaussian estimate was kept (code 8).
    MleFailed = 8,
}

impl RowStatus {
    /// Every status, in code order.
    pub const ALL: [RowStatus; 9] = [
        Self::Converged,
        Self::MaxIterations,
        Self::Singular,
        Self::OutOfWindow,
        Self::InvalidInput,
        Self::ZClamped,
        Self::OutsideMap,
        Self::ModelFlag,
        Self::MleFailed,
    ];

    /// The numeric code written to the `status` column.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The status with this code, or `None` for a code CKM does not define.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.code() == code)
    }

    /// One-line description (as in the tables' metadata).
    pub fn description(self) -> &'static str {
        match self {
            Self::Converged => "converged",
            Self::MaxIterations => "a fit hit the iteration limit",
            Self::Singular => "the fit's Hessian was singular",
            Self::OutOfWindow => "the fitted position left its window",
            Self::InvalidInput => "invalid fit input",
            Self::ZClamped => "z clamped to the calibrated range",
            Self::OutsideMap => "outside the channel map triangulation (affine used)",
            Self::ModelFlag => "spline-MLE goodness-of-fit flag (deviance or PSF scale)",
            Self::MleFailed => "spline-MLE failed (Gaussian estimate kept)",
        }
    }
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
    fn set(&mut self, field: Field, v: f64) -> bool {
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
fn integer_in(v: f64, max: f64) -> Option<u64> {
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

/// Where in the input an error was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Location {
    /// 1-based line number (CSV, NDJSON, and JSON syntax errors).
    Line(usize),
    /// 1-based row number in a JSON table's `rows`.
    Row(usize),
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(n) => write!(f, "line {n}"),
            Location::Row(n) => write!(f, "row {n}"),
        }
    }
}

/// Errors reading or writing tables.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TableError {
    /// A file could not be opened, read, written or renamed.
    #[error("{}: {source}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
    /// Reading from or writing to a stream failed.
    #[error("I/O error: {0}")]
    Io(#[from] io::Error),
    /// The input has no header line (or, for JSON, no content).
    #[error("the table is empty: no header line")]
    Empty,
    /// A row has a different number of fields than the header.
    #[error("{at}: expected {expected} fields (as in the header), found {found}")]
    FieldCount {
        /// Where.
        at: Location,
        /// Number of header fields.
        expected: usize,
        /// Number of fields in the row.
        found: usize,
    },
    /// A value could not be parsed or is out of range.
    #[error("{at}, column {column:?}: {message}")]
    Value {
        /// Where.
        at: Location,
        /// The column header or key.
        column: String,
        /// What is wrong, quoting the text.
        message: String,
    },
    /// The input is not well-formed (bad quoting, invalid UTF-8, invalid JSON).
    #[error("{at}: {message}")]
    Syntax {
        /// Where.
        at: Location,
        /// What is wrong.
        message: String,
    },
    /// A required column is absent.
    #[error("required column {0:?} is missing")]
    MissingColumn(&'static str),
    /// Two input columns fill the same field.
    #[error("column {0:?} appears more than once")]
    DuplicateColumn(String),
    /// A column is given in a unit that cannot be converted (e.g. `x [px]` without a pixel size).
    #[error("column {column:?}: unit {unit:?} is not supported (expected {expected})")]
    UnsupportedUnit {
        /// The column header or key.
        column: String,
        /// The unit found.
        unit: String,
        /// The accepted units.
        expected: &'static str,
    },
    /// An unknown table format name.
    #[error("unknown table format {0:?} (expected csv, json or ndjson)")]
    UnknownFormat(String),
}

/// A table file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum TableFormat {
    /// ThunderSTORM CSV (frame 1-based).
    Csv,
    /// JSON table `{"columns", "units", "rows", "metadata"}` (frame 0-based).
    Json,
    /// Newline-delimited JSON objects (frame 0-based).
    Ndjson,
}

impl TableFormat {
    /// The format implied by a path's extension (`.csv`, `.json`, `.ndjson` / `.jsonl`), if any.
    pub fn from_path(path: &Path) -> Option<Self> {
        let ext = path.extension()?.to_str()?;
        ext.parse().ok()
    }

    /// The usual file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            TableFormat::Csv => "csv",
            TableFormat::Json => "json",
            TableFormat::Ndjson => "ndjson",
        }
    }

    /// The HTTP media type.
    pub fn mime_type(self) -> &'static str {
        match self {
            TableFormat::Csv => "text/csv",
            TableFormat::Json => "application/json",
            TableFormat::Ndjson => "application/x-ndjson",
        }
    }
}

impl FromStr for TableFormat {
    type Err = TableError;

    /// Parses `csv`, `json`, `ndjson` or `jsonl` (case-insensitive).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "csv" => Ok(TableFormat::Csv),
            "json" => Ok(TableFormat::Json),
            "ndjson" | "jsonl" => Ok(TableFormat::Ndjson),
            _ => Err(TableError::UnknownFormat(s.to_owned())),
        }
    }
}

impl fmt::Display for TableFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.extension())
    }
}

// ---------------------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------------------

/// How non-finite numbers are spelled.
#[derive(Clone, Copy)]
enum NonFinite {
    /// `NaN`, `Infinity`, `-Infinity` (Java's `Double.parseDouble`, Rust's `f64::from_str`).
    Java,
    /// `null` (JSON).
    Null,
}

/// Appends `v` in shortest round-trip form (no exponent).
fn push_f64(buf: &mut String, v: f64, style: NonFinite) {
    if v.is_finite() {
        let _ = write!(buf, "{v}");
    } else {
        buf.push_str(match style {
            NonFinite::Null => "null",
            NonFinite::Java if v.is_nan() => "NaN",
            NonFinite::Java if v > 0.0 => "Infinity",
            NonFinite::Java => "-Infinity",
        });
    }
}

/// Appends the value of `column` for `loc` with row `id`; `frame_base` is added to the 0-based frame.
fn push_cell(
    buf: &mut String,
    column: &Column,
    loc: &Localization,
    id: u64,
    frame_base: u64,
    style: NonFinite,
) {
    let _ = match column.field {
        Field::Id => write!(buf, "{id}"),
        Field::Frame => write!(buf, "{}", u64::from(loc.frame) + frame_base),
        Field::Status => write!(buf, "{}", loc.status),
        f => {
            push_f64(buf, loc.get(f).unwrap_or(f64::NAN), style);
            Ok(())
        }
    };
}

/// Streaming ThunderSTORM CSV writer (frame 1-based); reuses one line buffer, so rows allocate nothing.
pub struct CsvWriter<W: Write> {
    out: W,
    line: String,
}

impl<W: Write> CsvWriter<W> {
    /// A writer on `out` (wrap files in a `BufWriter`).
    pub fn new(out: W) -> Self {
        Self {
            out,
            line: String::with_capacity(256),
        }
    }

    /// Writes the header line `"id","frame","x [nm]",...,"status"`.
    pub fn write_header(&mut self) -> io::Result<()> {
        self.line.clear();
        for (i, c) in COLUMNS.iter().enumerate() {
            if i > 0 {
                self.line.push(',');
            }
            self.line.push('"');
            self.line.push_str(c.header);
            self.line.push('"');
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    /// Writes one localisation with 1-based row `id`.
    pub fn write_row(&mut self, loc: &Localization, id: u64) -> io::Result<()> {
        self.line.clear();
        for (i, c) in COLUMNS.iter().enumerate() {
            if i > 0 {
                self.line.push(',');
            }
            push_cell(&mut self.line, c, loc, id, 1, NonFinite::Java);
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    /// Flushes and returns the inner writer.
    pub fn into_inner(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Streaming NDJSON writer (frame 0-based, one object per line, keys = column names).
pub struct NdjsonWriter<W: Write> {
    out: W,
    line: String,
}

impl<W: Write> NdjsonWriter<W> {
    /// A writer on `out` (wrap files in a `BufWriter`).
    pub fn new(out: W) -> Self {
        Self {
            out,
            line: String::with_capacity(512),
        }
    }

    /// Writes one localisation with 1-based row `id` as one line.
    pub fn write_row(&mut self, loc: &Localization, id: u64) -> io::Result<()> {
        self.line.clear();
        self.line.push('{');
        for (i, c) in COLUMNS.iter().enumerate() {
            if i > 0 {
                self.line.push(',');
            }
            self.line.push('"');
            self.line.push_str(c.name);
            self.line.push_str("\":");
            push_cell(&mut self.line, c, loc, id, 0, NonFinite::Null);
        }
        self.line.push_str("}\n");
        self.out.write_all(self.line.as_bytes())
    }

    /// Flushes and returns the inner writer.
    pub fn into_inner(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Streaming JSON-table writer (frame 0-based): `write_header`, then rows, then `finish` with the metadata.
pub struct JsonWriter<W: Write> {
    out: W,
    line: String,
    rows: u64,
}

impl<W: Write> JsonWriter<W> {
    /// A writer on `out` (wrap files in a `BufWriter`).
    pub fn new(out: W) -> Self {
        Self {
            out,
            line: String::with_capacity(256),
            rows: 0,
        }
    }

    /// Writes `{"columns":[...],"units":{...},"rows":[`.
    pub fn write_header(&mut self) -> io::Result<()> {
        let names: Vec<&str> = COLUMNS.iter().map(|c| c.name).collect();
        let units: serde_json::Map<String, Value> = COLUMNS
            .iter()
            .map(|c| (c.name.to_owned(), Value::from(c.unit)))
            .collect();
        self.out.write_all(b"{\"columns\":")?;
        serde_json::to_writer(&mut self.out, &names)?;
        self.out.write_all(b",\n\"units\":")?;
        serde_json::to_writer(&mut self.out, &units)?;
        self.out.write_all(b",\n\"rows\":[")
    }

    /// Writes one row `[id, frame, x, ...]` with 1-based row `id`.
    pub fn write_row(&mut self, loc: &Localization, id: u64) -> io::Result<()> {
        self.line.clear();
        self.line
            .push_str(if self.rows == 0 { "\n[" } else { ",\n[" });
        for (i, c) in COLUMNS.iter().enumerate() {
            if i > 0 {
                self.line.push(',');
            }
            push_cell(&mut self.line, c, loc, id, 0, NonFinite::Null);
        }
        self.line.push(']');
        self.rows += 1;
        self.out.write_all(self.line.as_bytes())
    }

    /// Closes the rows, writes `"metadata"` and the closing brace; flushes and returns the inner writer.
    pub fn finish(mut self, metadata: &Value) -> io::Result<W> {
        self.out.write_all(b"\n],\n\"metadata\":")?;
        serde_json::to_writer(&mut self.out, metadata)?;
        self.out.write_all(b"}\n")?;
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Writes `table` as ThunderSTORM CSV.
pub fn write_csv<W: Write>(table: &LocTable, out: W) -> io::Result<()> {
    let mut w = CsvWriter::new(out);
    w.write_header()?;
    for (i, loc) in table.rows.iter().enumerate() {
        w.write_row(loc, i as u64 + 1)?;
    }
    w.into_inner().map(drop)
}

/// Writes `table` as a JSON table (with its metadata).
pub fn write_json<W: Write>(table: &LocTable, out: W) -> io::Result<()> {
    let mut w = JsonWriter::new(out);
    w.write_header()?;
    for (i, loc) in table.rows.iter().enumerate() {
        w.write_row(loc, i as u64 + 1)?;
    }
    w.finish(&table.metadata).map(drop)
}

/// Writes `table` as NDJSON (metadata is not written).
pub fn write_ndjson<W: Write>(table: &LocTable, out: W) -> io::Result<()> {
    let mut w = NdjsonWriter::new(out);
    for (i, loc) in table.rows.iter().enumerate() {
        w.write_row(loc, i as u64 + 1)?;
    }
    w.into_inner().map(drop)
}

/// Writes `table` in `format`.
pub fn write<W: Write>(table: &LocTable, out: W, format: TableFormat) -> io::Result<()> {
    match format {
        TableFormat::Csv => write_csv(table, out),
        TableFormat::Json => write_json(table, out),
        TableFormat::Ndjson => write_ndjson(table, out),
    }
}

pub use crate::util::write_atomic_with as write_atomic;

/// Writes `table` to `path` in `format`, atomically ([`write_atomic`]).
pub fn write_path(table: &LocTable, path: &Path, format: TableFormat) -> Result<(), TableError> {
    write_atomic(path, |w| write(table, w, format)).map_err(|source| TableError::File {
        path: path.to_owned(),
        source,
    })
}

// ---------------------------------------------------------------------------------------------------------
// Reading: column resolution shared by all formats
// ---------------------------------------------------------------------------------------------------------

/// What an input column fills: up to two fields (ThunderSTORM's `sigma` fills both widths) and the factor
/// that converts its unit to the column's own unit.
#[derive(Debug, Clone, Copy)]
struct Target {
    fields: [Option<Field>; 2],
    scale: f64,
}

/// Splits `"x [nm]"` into `("x", Some("nm"))`; `"x"` into `("x", None)`.
fn split_header(h: &str) -> (&str, Option<&str>) {
    let h = h.trim();
    if let (Some(open), true) = (h.rfind('['), h.ends_with(']')) {
        (h[..open].trim(), Some(h[open + 1..h.len() - 1].trim()))
    } else {
        (h, None)
    }
}

/// Factor converting `unit` to the canonical unit of `q`, or the list of accepted units.
fn unit_scale(q: Quantity, unit: Option<&str>) -> Result<f64, &'static str> {
    let Some(u) = unit.filter(|u| !u.is_empty()) else {
        return Ok(1.0);
    };
    let u = u.to_lowercase();
    match q {
        Quantity::Length => match u.as_str() {
            "nm" => Ok(1.0),
            "um" | "µm" | "μm" => Ok(1000.0),
            _ => Err("nm or um"),
        },
        Quantity::Photons | Quantity::PhotonsPerPixel => match u.as_str() {
            "photon" | "photons" | "e-" | "e⁻" | "e-/px" | "e⁻/px" | "photon/px" => Ok(1.0),
            _ => Err("photon or e-"),
        },
        Quantity::Index | Quantity::Unitless => Err("no unit"),
    }
}

/// Resolves an input column header/key (with an optional unit given separately, as in a JSON `units`
/// map) to the fields it fills; `Ok(None)` for extra columns, which are ignored.
fn resolve(header: &str, explicit_unit: Option<&str>) -> Result<Option<Target>, TableError> {
    let (name, unit) = split_header(header);
    let unit = unit.or(explicit_unit);
    let (fields, quantity) =
        if let Some(c) = COLUMNS.iter().find(|c| c.name.eq_ignore_ascii_case(name)) {
            ([Some(c.field), None], c.quantity)
        } else if name.eq_ignore_ascii_case("sigma") {
            ([Some(Field::Sigma1), Some(Field::Sigma2)], Quantity::Length)
        } else if name.eq_ignore_ascii_case("uncertainty") {
            ([Some(Field::UncertaintyXy), None], Quantity::Length)
        } else {
            return Ok(None);
        };
    let scale = unit_scale(quantity, unit).map_err(|expected| TableError::UnsupportedUnit {
        column: header.trim().to_owned(),
        unit: unit.unwrap_or_default().to_owned(),
        expected,
    })?;
    Ok(Some(Target { fields, scale }))
}

/// Fields that every row must have.
const REQUIRED: [Field; 3] = [Field::Frame, Field::X, Field::Y];

/// The name used in messages for a field.
fn field_name(f: Field) -> &'static str {
    COLUMNS
        .iter()
        .find(|c| c.field == f)
        .map_or("?", |c| c.name)
}

/// Bit set of fields.
#[derive(Default, Clone, Copy)]
struct FieldSet(u32);

impl FieldSet {
    /// Inserts `f`; false if it was already present.
    fn insert(&mut self, f: Field) -> bool {
        let bit = 1u32 << (f as u32);
        let fresh = self.0 & bit == 0;
        self.0 |= bit;
        fresh
    }
    fn contains(self, f: Field) -> bool {
        self.0 & (1u32 << (f as u32)) != 0
    }
    /// Error for the first required field not present.
    fn check_required(self) -> Result<(), TableError> {
        match REQUIRED.iter().find(|f| !self.contains(**f)) {
            Some(f) => Err(TableError::MissingColumn(field_name(*f))),
            None => Ok(()),
        }
    }
}

/// The row every reader starts from: defaults for missing optional columns.
fn template() -> Localization {
    Localization::new(0, f64::NAN, f64::NAN, 0.0)
}

/// Stores one input value (a number, or `None` for an empty field / null) into `loc`. `frame_base` (1 for
/// CSV, 0 for JSON) is subtracted from frames.
fn apply(
    loc: &mut Localization,
    target: &Target,
    value: Option<f64>,
    frame_base: u32,
    at: Location,
    column: &str,
) -> Result<(), TableError> {
    let bad = |message: String| TableError::Value {
        at,
        column: column.to_owned(),
        message,
    };
    for f in target.fields.iter().flatten() {
        let ok = match (value, f) {
            (None, Field::Frame | Field::Status) => return Err(bad("missing value".into())),
            (None, _) => loc.set(*f, f64::NAN),
            (Some(v), Field::Frame) => loc.set(*f, v - f64::from(frame_base)),
            (Some(v), _) => loc.set(*f, v * target.scale),
        };
        if !ok {
            let v = value.unwrap_or(f64::NAN);
            return Err(bad(match f {
                Field::Frame => format!("{v} is not a valid {frame_base}-based frame number"),
                _ => format!("{v} is not a status code (0..=255)"),
            }));
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// CSV reading
// ---------------------------------------------------------------------------------------------------------

/// Splits CSV lines into fields (RFC 4180 quoting within one line), reusing its buffers.
#[derive(Default)]
struct CsvSplitter {
    buf: String,
    spans: Vec<(usize, usize)>,
}

impl CsvSplitter {
    fn split(&mut self, line: &str) -> Result<(), &'static str> {
        self.buf.clear();
        self.spans.clear();
        let mut start = 0;
        let mut in_quotes = false;
        let mut chars = line.chars().peekable();
        while let Some(c) = chars.next() {
            if in_quotes {
                if c == '"' {
                    if chars.peek() == Some(&'"') {
                        chars.next();
                        self.buf.push('"');
                    } else {
                        in_quotes = false;
                    }
                } else {
                    self.buf.push(c);
                }
            } else if c == ',' {
                self.spans.push((start, self.buf.len()));
                start = self.buf.len();
            } else if c == '"' && self.buf[start..].trim().is_empty() {
                self.buf.truncate(start);
                in_quotes = true;
            } else {
                self.buf.push(c);
            }
        }
        if in_quotes {
            return Err("unterminated quoted field");
        }
        self.spans.push((start, self.buf.len()));
        Ok(())
    }

    fn len(&self) -> usize {
        self.spans.len()
    }

    fn get(&self, i: usize) -> &str {
        self.spans
            .get(i)
            .and_then(|&(a, b)| self.buf.get(a..b))
            .unwrap_or("")
    }
}

/// Yields the non-blank lines of a text stream with their 1-based line numbers, reusing one buffer; strips
/// a UTF-8 byte-order mark and line ends.
struct Lines<R: Read> {
    r: BufReader<R>,
    raw: Vec<u8>,
    lineno: usize,
}

impl<R: Read> Lines<R> {
    fn new(reader: R) -> Self {
        Self {
            r: BufReader::new(reader),
            raw: Vec::with_capacity(512),
            lineno: 0,
        }
    }

    fn next_line(&mut self) -> Result<Option<(&str, Location)>, TableError> {
        let (at, a, b) = loop {
            self.raw.clear();
            if self.r.read_until(b'\n', &mut self.raw)? == 0 {
                return Ok(None);
            }
            self.lineno += 1;
            let at = Location::Line(self.lineno);
            let text = std::str::from_utf8(&self.raw).map_err(|e| TableError::Syntax {
                at,
                message: format!("invalid UTF-8 ({e})"),
            })?;
            let line = text
                .trim_start_matches('\u{feff}')
                .trim_end_matches(['\n', '\r']);
            if !line.trim().is_empty() {
                let a = text.len() - text.trim_start_matches('\u{feff}').len();
                break (at, a, a + line.len());
            }
        };
        // Offsets, not a borrow, leave the loop: the slice is valid UTF-8 (checked above).
        let line = std::str::from_utf8(&self.raw[a..b]).unwrap_or_default();
        Ok(Some((line, at)))
    }
}

/// Reads CSV records: calls `header` on the first non-blank line and `row` on every following non-blank
/// line (with its location), after checking that it has as many fields as the header.
fn read_csv_records<R: Read, H>(
    reader: R,
    header: impl FnOnce(&CsvSplitter) -> Result<H, TableError>,
    mut row: impl FnMut(&H, &CsvSplitter, Location) -> Result<(), TableError>,
) -> Result<(), TableError> {
    let mut lines = Lines::new(reader);
    let mut split = CsvSplitter::default();
    let syntax = |at, m: &str| TableError::Syntax {
        at,
        message: m.to_owned(),
    };
    let Some((line, at)) = lines.next_line()? else {
        return Err(TableError::Empty);
    };
    split.split(line).map_err(|m| syntax(at, m))?;
    let h = header(&split)?;
    let expected = split.len();
    while let Some((line, at)) = lines.next_line()? {
        split.split(line).map_err(|m| syntax(at, m))?;
        if split.len() != expected {
            return Err(TableError::FieldCount {
                at,
                expected,
                found: split.len(),
            });
        }
        row(&h, &split, at)?;
    }
    Ok(())
}

/// Parses a CSV cell: `None` if empty, else the number or an error quoting the text.
fn parse_cell(s: &str, at: Location, column: &str) -> Result<Option<f64>, TableError> {
    let s = s.trim();
    if s.is_empty() {
        return Ok(None);
    }
    s.parse::<f64>().map(Some).map_err(|_| TableError::Value {
        at,
        column: column.to_owned(),
        message: format!("{s:?} is not a number"),
    })
}

/// Maps each header field to its target; checks duplicates and required columns.
fn resolve_headers<'a>(
    names: impl Iterator<Item = (&'a str, Option<&'a str>)>,
) -> Result<Vec<Option<Target>>, TableError> {
    let mut seen = FieldSet::default();
    let mut targets = Vec::new();
    for (name, unit) in names {
        let t = resolve(name, unit)?;
        if let Some(t) = &t {
            for f in t.fields.iter().flatten() {
                if !seen.insert(*f) {
                    return Err(TableError::DuplicateColumn(name.trim().to_owned()));
                }
            }
        }
        targets.push(t);
    }
    seen.check_required()?;
    Ok(targets)
}

/// Reads a ThunderSTORM-style CSV table (frame 1-based in the file). See the module docs for the
/// tolerated variations and defaults. Metadata is `{}`.
///
/// # Errors
/// Syntax, field-count and value errors name the line; missing required columns (`frame`, `x`, `y`),
/// duplicate columns and unsupported units are errors.
pub fn read_csv<R: Read>(reader: R) -> Result<LocTable, TableError> {
    let mut rows = Vec::new();
    read_csv_records(
        reader,
        |h| {
            let headers: Vec<String> = (0..h.len()).map(|i| h.get(i).trim().to_owned()).collect();
            let targets = resolve_headers(headers.iter().map(|s| (s.as_str(), None)))?;
            Ok((headers, targets))
        },
        |(headers, targets), split, at| {
            let mut loc = template();
            for (i, t) in targets.iter().enumerate() {
                if let Some(t) = t {
                    let column = headers.get(i).map_or("", String::as_str);
                    let v = parse_cell(split.get(i), at, column)?;
                    apply(&mut loc, t, v, 1, at, column)?;
                }
            }
            rows.push(loc);
            Ok(())
        },
    )?;
    Ok(LocTable::new(rows))
}

// ---------------------------------------------------------------------------------------------------------
// JSON and NDJSON reading
// ---------------------------------------------------------------------------------------------------------

/// One JSON value in a row: a number, `null`, or anything else (only allowed in extra columns).
#[derive(Debug, Clone, Copy)]
enum JsonCell {
    Num(f64),
    Null,
    Other,
}

impl<'de> Deserialize<'de> for JsonCell {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = JsonCell;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a JSON value")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<JsonCell, E> {
                Ok(JsonCell::Num(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<JsonCell, E> {
                Ok(JsonCell::Num(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<JsonCell, E> {
                Ok(JsonCell::Num(v as f64))
            }
            fn visit_unit<E: de::Error>(self) -> Result<JsonCell, E> {
                Ok(JsonCell::Null)
            }
            fn visit_none<E: de::Error>(self) -> Result<JsonCell, E> {
                Ok(JsonCell::Null)
            }
            fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<JsonCell, D::Error> {
                JsonCell::deserialize(d)
            }
            fn visit_bool<E: de::Error>(self, _: bool) -> Result<JsonCell, E> {
                Ok(JsonCell::Other)
            }
            fn visit_str<E: de::Error>(self, _: &str) -> Result<JsonCell, E> {
                Ok(JsonCell::Other)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut a: A) -> Result<JsonCell, A::Error> {
                while a.next_element::<IgnoredAny>()?.is_some() {}
                Ok(JsonCell::Other)
            }
            fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<JsonCell, A::Error> {
                while a.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
                Ok(JsonCell::Other)
            }
        }
        d.deserialize_any(V)
    }
}

impl JsonCell {
    /// The number (`None` for null), or an error for non-numbers.
    fn number(self, at: Location, column: &str) -> Result<Option<f64>, TableError> {
        match self {
            JsonCell::Num(v) => Ok(Some(v)),
            JsonCell::Null => Ok(None),
            JsonCell::Other => Err(TableError::Value {
                at,
                column: column.to_owned(),
                message: "not a number".into(),
            }),
        }
    }
}

fn empty_object() -> Value {
    Value::Object(serde_json::Map::new())
}

#[derive(Deserialize)]
struct JsonTableIn {
    columns: Vec<String>,
    #[serde(default)]
    units: BTreeMap<String, String>,
    rows: Vec<Vec<JsonCell>>,
    #[serde(default = "empty_object")]
    metadata: Value,
}

fn json_syntax(e: serde_path_to_error::Error<serde_json::Error>) -> TableError {
    let line = e.inner().line();
    let path = e.path().to_string();
    TableError::Syntax {
        at: Location::Line(line),
        message: if path == "." {
            e.inner().to_string()
        } else {
            format!("at {path}: {}", e.inner())
        },
    }
}

fn table_from_json(t: JsonTableIn) -> Result<LocTable, TableError> {
    let targets = resolve_headers(
        t.columns
            .iter()
            .map(|c| (c.as_str(), t.units.get(c).map(String::as_str))),
    )?;
    let mut rows = Vec::with_capacity(t.rows.len());
    for (r, cells) in t.rows.iter().enumerate() {
        let at = Location::Row(r + 1);
        if cells.len() != targets.len() {
            return Err(TableError::FieldCount {
                at,
                expected: targets.len(),
                found: cells.len(),
            });
        }
        let mut loc = template();
        for ((t, cell), name) in targets.iter().zip(cells).zip(&t.columns) {
            if let Some(t) = t {
                let v = cell.number(at, name)?;
                apply(&mut loc, t, v, 0, at, name)?;
            }
        }
        rows.push(loc);
    }
    Ok(LocTable {
        rows,
        metadata: t.metadata,
    })
}

/// Reads a JSON table `{"columns", "units", "rows", "metadata"}` (frame 0-based). Columns may be in any
/// order and extra columns are ignored; `units` is optional (a listed unit is converted as for CSV headers).
///
/// # Errors
/// JSON syntax errors name the line; row errors name the row.
pub fn read_json<R: Read>(reader: R) -> Result<LocTable, TableError> {
    let mut de = serde_json::Deserializer::from_reader(BufReader::new(reader));
    let t: JsonTableIn = serde_path_to_error::deserialize(&mut de).map_err(json_syntax)?;
    de.end().map_err(|e| TableError::Syntax {
        at: Location::Line(e.line()),
        message: e.to_string(),
    })?;
    table_from_json(t)
}

/// Reads NDJSON (one object per line, keys = column names, frame 0-based; blank lines skipped). Metadata
/// is `{}`.
///
/// # Errors
/// Every error names the line; each line needs `frame`, `x` and `y`.
pub fn read_ndjson<R: Read>(reader: R) -> Result<LocTable, TableError> {
    let mut lines = Lines::new(reader);
    let mut rows = Vec::new();
    while let Some((line, at)) = lines.next_line()? {
        let obj: BTreeMap<String, JsonCell> =
            serde_json::from_str(line).map_err(|e| TableError::Syntax {
                at,
                message: e.to_string(),
            })?;
        let mut loc = template();
        let mut seen = FieldSet::default();
        for (key, cell) in &obj {
            let Some(t) = resolve(key, None)? else {
                continue;
            };
            for f in t.fields.iter().flatten() {
                if !seen.insert(*f) {
                    return Err(TableError::DuplicateColumn(key.clone()));
                }
            }
            apply(&mut loc, &t, cell.number(at, key)?, 0, at, key)?;
        }
        if let Err(TableError::MissingColumn(c)) = seen.check_required() {
            return Err(TableError::Value {
                at,
                column: c.to_owned(),
                message: "required key is missing".into(),
            });
        }
        rows.push(loc);
    }
    Ok(LocTable::new(rows))
}

/// Reads a table in `format`.
pub fn read<R: Read>(reader: R, format: TableFormat) -> Result<LocTable, TableError> {
    match format {
        TableFormat::Csv => read_csv(reader),
        TableFormat::Json => read_json(reader),
        TableFormat::Ndjson => read_ndjson(reader),
    }
}

/// Guesses the format of a table's text: a JSON object spanning more than the first line (or whose first
/// line has a `"columns"` key) is JSON, a first line that is a complete JSON object is NDJSON, anything
/// else is CSV.
pub fn sniff_format(text: &str) -> TableFormat {
    let text = text.trim_start_matches('\u{feff}').trim_start();
    if !text.starts_with('{') {
        return TableFormat::Csv;
    }
    let first = text.lines().next().unwrap_or("");
    match serde_json::from_str::<serde_json::Map<String, Value>>(first) {
        Ok(obj) if !obj.contains_key("columns") => TableFormat::Ndjson,
        _ => TableFormat::Json,
    }
}

/// Reads a table file; the format comes from the extension (`.csv`, `.json`, `.ndjson`, `.jsonl`) or, for
/// other names, from the content ([`sniff_format`]).
///
/// # Errors
/// [`TableError::File`] if the file cannot be read; otherwise as the format's reader.
pub fn read_path(path: &Path) -> Result<LocTable, TableError> {
    let file_err = |source| TableError::File {
        path: path.to_owned(),
        source,
    };
    match TableFormat::from_path(path) {
        Some(format) => read(std::fs::File::open(path).map_err(file_err)?, format),
        None => {
            let text = std::fs::read_to_string(path).map_err(file_err)?;
            read(text.as_bytes(), sniff_format(&text))
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// Ground truth
// ---------------------------------------------------------------------------------------------------------

/// One simulated emitter: the ground truth for scoring. Frame 0-based in memory, 1-based in `truth.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthRow {
    /// Frame index, 0-based.
    pub frame: u32,
    /// x position (nm), reference-channel frame, no cubic-mask translation.
    pub x_nm: f64,
    /// y position (nm).
    pub y_nm: f64,
    /// z position (nm), calibration-stack axial frame.
    pub z_nm: f64,
    /// Photons emitted into both channels (e⁻).
    pub photons: f64,
    /// Background (e⁻ per pixel per channel).
    pub background: f64,
}

/// The `truth.csv` header line (without the newline).
pub const TRUTH_HEADER: &str = "frame,x_nm,y_nm,z_nm,photons,background";

/// Writes truth rows as `truth.csv` text (frame 1-based).
pub fn write_truth<W: Write>(rows: &[TruthRow], mut out: W) -> io::Result<()> {
    let mut line = String::with_capacity(128);
    out.write_all(TRUTH_HEADER.as_bytes())?;
    out.write_all(b"\n")?;
    for r in rows {
        line.clear();
        let _ = write!(line, "{}", u64::from(r.frame) + 1);
        for v in [r.x_nm, r.y_nm, r.z_nm, r.photons, r.background] {
            line.push(',');
            push_f64(&mut line, v, NonFinite::Java);
        }
        line.push('\n');
        out.write_all(line.as_bytes())?;
    }
    out.flush()
}

/// Writes `truth.csv` atomically ([`write_atomic`]).
pub fn write_truth_csv(path: &Path, rows: &[TruthRow]) -> Result<(), TableError> {
    write_atomic(path, |w| write_truth(rows, w)).map_err(|source| TableError::File {
        path: path.to_owned(),
        source,
    })
}

/// Reads `truth.csv` text (frame 1-based in the file). Columns may be in any order, headers quoted or not,
/// extra columns ignored; `frame`, `x_nm`, `y_nm` are required, a missing `z_nm` is 0, missing
/// `photons` / `background` are NaN.
///
/// # Errors
/// As [`read_csv`]: errors name the line and column.
pub fn read_truth<R: Read>(reader: R) -> Result<Vec<TruthRow>, TableError> {
    const NAMES: [&str; 6] = ["frame", "x_nm", "y_nm", "z_nm", "photons", "background"];
    let mut rows = Vec::new();
    read_csv_records(
        reader,
        |h| {
            let mut index = [None::<usize>; 6];
            for i in 0..h.len() {
                let name = h.get(i).trim();
                if let Some(k) = NAMES.iter().position(|n| n.eq_ignore_ascii_case(name)) {
                    if index[k].replace(i).is_some() {
                        return Err(TableError::DuplicateColumn(name.to_owned()));
                    }
                }
            }
            for k in 0..3 {
                if index[k].is_none() {
                    return Err(TableError::MissingColumn(NAMES[k]));
                }
            }
            Ok(index)
        },
        |index, split, at| {
            // Defaults for absent columns; an empty field in a present column is NaN.
            let mut v = [f64::NAN, f64::NAN, f64::NAN, 0.0, f64::NAN, f64::NAN];
            for (k, slot) in v.iter_mut().enumerate() {
                if let Some(i) = index[k] {
                    *slot = parse_cell(split.get(i), at, NAMES[k])?.unwrap_or(f64::NAN);
                }
            }
            let frame =
                integer_in(v[0] - 1.0, f64::from(u32::MAX)).ok_or_else(|| TableError::Value {
                    at,
                    column: "frame".into(),
                    message: format!("{} is not a valid 1-based frame number", v[0]),
                })? as u32;
            rows.push(TruthRow {
                frame,
                x_nm: v[1],
                y_nm: v[2],
                z_nm: v[3],
                photons: v[4],
                background: v[5],
            });
            Ok(())
        },
    )?;
    Ok(rows)
}

/// Reads a `truth.csv` file ([`read_truth`]).
pub fn read_truth_csv(path: &Path) -> Result<Vec<TruthRow>, TableError> {
    let f = std::fs::File::open(path).map_err(|source| TableError::File {
        path: path.to_owned(),
        source,
    })?;
    read_truth(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Equal within `ulps` units in the last place (0 = bitwise), NaN equal to NaN, ±0 equal.
    fn within_ulps(a: f64, b: f64, ulps: u64) -> bool {
        (a.is_nan() && b.is_nan())
            || (a == 0.0 && b == 0.0)
            || (a.is_sign_negative() == b.is_sign_negative()
                && a.to_bits().abs_diff(b.to_bits()) <= ulps)
    }

    /// Row equality over every column; floats within `ulps` (CSV: 0; JSON: 1, as serde_json's default
    /// float parser is not correctly rounded).
    fn assert_rows_eq(a: &[Localization], b: &[Localization], ulps: u64) {
        assert_eq!(a.len(), b.len());
        for (i, (p, q)) in a.iter().zip(b).enumerate() {
            for c in COLUMNS {
                if let (Some(u), Some(v)) = (p.get(c.field), q.get(c.field)) {
                    assert!(
                        within_ulps(u, v, ulps),
                        "row {i} column {}: {u} vs {v}",
                        c.name
                    );
                }
            }
        }
    }

    /// A table exercising awkward values: NaN, infinities, tiny, huge, negative, frame 0 and u32::MAX.
    fn sample() -> LocTable {
        let mut rows = Vec::new();
        for i in 0..20u32 {
            let f = f64::from(i);
            let mut l = Localization::new(
                i * 7,
                1234.5678 + f * 0.1,
                -98.765_432_1 * f,
                f * 1e-9 - 300.0,
            );
            l.sigma1_nm = 150.0 + f / 3.0;
            l.sigma2_nm = 160.0 - f / 7.0;
            l.intensity = 4000.0 * f.sqrt();
            l.offset = 10.0 / (f + 1.0);
            l.bkgstd = 3.2;
            l.chi2 = 1e12 + f;
            l.uncertainty_xy_nm = 0.1 + 0.2;
            l.uncertainty_z_nm = 40.0 * f;
            l.uncertainty_x_nm = 1.0 / 3.0;
            l.uncertainty_y_nm = 2.0 / 3.0;
            l.disparity_nm = -123.456e-3 * f;
            l.status = (i % 5) as u8;
            rows.push(l);
        }
        let mut odd = Localization::new(u32::MAX, f64::MIN_POSITIVE, 1e300, -0.0);
        odd.chi2 = f64::INFINITY;
        odd.disparity_nm = f64::NEG_INFINITY;
        odd.status = 255;
        rows.push(odd);
        rows.push(Localization::new(0, 0.0, 0.0, 0.0));
        LocTable {
            rows,
            metadata: serde_json::json!({"source": "test", "pixel_size_nm": 162.5}),
        }
    }

    /// What JSON gives back: it has no infinities, they are written null and read as NaN.
    fn without_infinities(rows: &[Localization]) -> Vec<Localization> {
        let mut out = rows.to_vec();
        for l in &mut out {
            for v in [&mut l.chi2, &mut l.disparity_nm] {
                if v.is_infinite() {
                    *v = f64::NAN;
                }
            }
        }
        out
    }

    const EXPECTED_HEADER: &str =
        "\"id\",\"frame\",\"x [nm]\",\"y [nm]\",\"z [nm]\",\"sigma1 [nm]\",\
\"sigma2 [nm]\",\"intensity [photon]\",\"offset [photon]\",\"bkgstd [photon]\",\"chi2\",\
\"uncertainty_xy [nm]\",\"uncertainty_z [nm]\",\"uncertainty_x [nm]\",\"uncertainty_y [nm]\",\
\"disparity [nm]\",\"status\"";

    #[test]
    fn csv_header_matches_conventions() {
        let mut buf = Vec::new();
        write_csv(&LocTable::default(), &mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert_eq!(text, format!("{EXPECTED_HEADER}\n"));
    }

    #[test]
    fn csv_round_trip_is_exact() {
        let t = sample();
        let mut buf = Vec::new();
        write_csv(&t, &mut buf).unwrap();
        let back = read_csv(buf.as_slice()).unwrap();
        assert_rows_eq(&t.rows, &back.rows, 0);
        assert_eq!(back.metadata, empty_object());
    }

    #[test]
    fn json_round_trip_within_one_ulp_and_keeps_metadata() {
        let t = sample();
        let mut buf = Vec::new();
        write_json(&t, &mut buf).unwrap();
        let back = read_json(buf.as_slice()).unwrap();
        assert_rows_eq(&without_infinities(&t.rows), &back.rows, 1);
        assert_eq!(back.metadata, t.metadata);
        // And it is valid JSON with the documented layout.
        let v: Value = serde_json::from_slice(&buf).unwrap();
        let names: Vec<&str> = COLUMNS.iter().map(|c| c.name).collect();
        assert_eq!(v["columns"], serde_json::json!(names));
        assert_eq!(v["units"]["x"], "nm");
        assert_eq!(v["units"]["intensity"], "e-");
        assert_eq!(v["rows"].as_array().unwrap().len(), t.rows.len());
    }

    #[test]
    fn ndjson_round_trip_within_one_ulp() {
        let t = sample();
        let mut buf = Vec::new();
        write_ndjson(&t, &mut buf).unwrap();
        let text = String::from_utf8(buf.clone()).unwrap();
        assert_eq!(text.lines().count(), t.rows.len());
        let back = read_ndjson(buf.as_slice()).unwrap();
        assert_rows_eq(&without_infinities(&t.rows), &back.rows, 1);
        // Every line also parses with the serde derive of `Localization` (same key names).
        for (line, a) in text.lines().zip(&t.rows) {
            let l: Localization = serde_json::from_str(line).unwrap();
            assert_eq!(l.frame, a.frame);
            assert!(within_ulps(l.sigma1_nm, a.sigma1_nm, 1));
        }
    }

    #[test]
    fn frames_are_one_based_in_csv_and_zero_based_in_json() {
        let t = LocTable::new(vec![
            Localization::new(0, 1.5, 2.5, 3.5),
            Localization::new(41, 0.0, 0.0, 0.0),
        ]);
        let mut csv = Vec::new();
        write_csv(&t, &mut csv).unwrap();
        let csv = String::from_utf8(csv).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert!(lines[1].starts_with("1,1,1.5,2.5,3.5,NaN,"), "{}", lines[1]);
        assert!(lines[2].starts_with("2,42,0,0,0,"), "{}", lines[2]);

        let mut json = Vec::new();
        write_json(&t, &mut json).unwrap();
        let v: Value = serde_json::from_slice(&json).unwrap();
        assert_eq!(v["rows"][0][0], 1);
        assert_eq!(v["rows"][0][1], 0);
        assert_eq!(v["rows"][1][1], 41);
        assert!(v["rows"][0][5].is_null());

        let mut nd = Vec::new();
        write_ndjson(&t, &mut nd).unwrap();
        let first: Value =
            serde_json::from_str(String::from_utf8(nd).unwrap().lines().next().unwrap()).unwrap();
        assert_eq!(first["id"], 1);
        assert_eq!(first["frame"], 0);
        assert_eq!(first["x"], 1.5);
    }

    #[test]
    fn reads_thunderstorm_csv_in_other_order_with_extra_columns() {
        // As ThunderSTORM writes a 2D result (floats for id/frame, "sigma", "uncertainty"), columns shuffled
        // and two extra columns, one quoted text with a comma.
        let text = "\"y [nm]\",\"detections\",\"x [nm]\",\"id\",\"frame\",\"sigma [nm]\",\"intensity [photon]\",\
\"offset [photon]\",\"bkgstd [photon]\",\"uncertainty [nm]\",\"note\"\r\n\
2345.6,1.0,1234.5,1.0,1.0,150.2,2000.0,10.0,3.0,12.5,\"a, b\"\r\n\
\r\n\
7.25,2.0,-8.5,2.0,3.0,99.0,1e3,0.5,0.25,7.0,plain\r\n";
        let t = read_csv(text.as_bytes()).unwrap();
        assert_eq!(t.rows.len(), 2);
        let a = &t.rows[0];
        assert_eq!((a.frame, a.x_nm, a.y_nm, a.z_nm), (0, 1234.5, 2345.6, 0.0));
        assert_eq!(
            (a.sigma1_nm, a.sigma2_nm, a.intensity),
            (150.2, 150.2, 2000.0)
        );
        assert_eq!(
            (a.offset, a.bkgstd, a.uncertainty_xy_nm, a.status),
            (10.0, 3.0, 12.5, 0)
        );
        assert!(a.chi2.is_nan() && a.uncertainty_z_nm.is_nan() && a.disparity_nm.is_nan());
        let b = &t.rows[1];
        assert_eq!(
            (b.frame, b.x_nm, b.y_nm, b.intensity),
            (2, -8.5, 7.25, 1000.0)
        );

        // Unquoted headers, bare names, micrometres.
        let text = "frame,x [um],y,z [µm],status\n5,1.5,-2,0.25,3\n";
        let t = read_csv(text.as_bytes()).unwrap();
        let l = &t.rows[0];
        assert_eq!(
            (l.frame, l.x_nm, l.y_nm, l.z_nm, l.status),
            (4, 1500.0, -2.0, 250.0, 3)
        );
    }

    #[test]
    fn malformed_csv_errors_name_the_line() {
        let head = format!("{EXPECTED_HEADER}\n");
        let good = "1,1,1,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n";
        // Wrong field count on line 3.
        let text = format!("{head}{good}1,2,3\n");
        let e = read_csv(text.as_bytes()).unwrap_err();
        assert!(
            matches!(
                e,
                TableError::FieldCount {
                    at: Location::Line(3),
                    expected: 17,
                    found: 3
                }
            ),
            "{e:?}"
        );
        assert!(e.to_string().contains("line 3"), "{e}");
        // Non-numeric value on line 2.
        let text = format!("{head}1,1,abc,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n");
        let e = read_csv(text.as_bytes()).unwrap_err();
        assert!(
            e.to_string().contains("line 2") && e.to_string().contains("x [nm]"),
            "{e}"
        );
        assert!(e.to_string().contains("abc"), "{e}");
        // Frame 0 is not a 1-based frame; fractional status; unterminated quote.
        for (bad, needle) in [
            ("1,0,1,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n", "frame"),
            ("1,1,1,2,3,4,5,6,7,8,9,10,11,12,13,14,0.5\n", "status"),
            ("1,1,\"1,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n", "unterminated"),
        ] {
            let e = read_csv(format!("{head}{good}{bad}").as_bytes()).unwrap_err();
            assert!(
                e.to_string().contains("line 3") && e.to_string().contains(needle),
                "{e}"
            );
        }
        // Missing required column, duplicate column, unsupported unit, empty input.
        assert!(matches!(
            read_csv("frame,y\n1,2\n".as_bytes()),
            Err(TableError::MissingColumn("x"))
        ));
        assert!(matches!(
            read_csv("frame,x,y,x [nm]\n1,2,3,4\n".as_bytes()),
            Err(TableError::DuplicateColumn(_))
        ));
        let e = read_csv("frame,x [px],y [px]\n1,2,3\n".as_bytes()).unwrap_err();
        assert!(matches!(e, TableError::UnsupportedUnit { .. }), "{e:?}");
        assert!(matches!(
            read_csv("\n\n".as_bytes()),
            Err(TableError::Empty)
        ));
    }

    #[test]
    fn malformed_json_and_ndjson_errors_name_the_place() {
        let e = read_json(r#"{"columns":["frame","x","y"],"rows":[[0,1,2],[0,1]]}"#.as_bytes())
            .unwrap_err();
        assert!(e.to_string().contains("row 2"), "{e}");
        let e = read_json(r#"{"columns":["frame","x","y"],"rows":[[0,"a",2]]}"#.as_bytes())
            .unwrap_err();
        assert!(
            e.to_string().contains("row 1") && e.to_string().contains("\"x\""),
            "{e}"
        );
        let e = read_json("{\"columns\":[\"frame\",\"x\",\"y\"],\n\"rows\":[[0,1,2]\n".as_bytes())
            .unwrap_err();
        assert!(matches!(e, TableError::Syntax { .. }), "{e:?}");
        let e = read_ndjson("{\"frame\":0,\"x\":1,\"y\":2}\n{\"frame\":0,\"x\":1}\n".as_bytes())
            .unwrap_err();
        assert!(
            e.to_string().contains("line 2") && e.to_string().contains('y'),
            "{e}"
        );
        let e = read_ndjson(
            "{\"frame\":0,\"x\":1,\"y\":2}\n\n{\"frame\":0.5,\"x\":1,\"y\":2}\n".as_bytes(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("line 3"), "{e}");
        // JSON units are honoured; extra columns with strings are ignored.
        let t = read_json(
            r#"{"columns":["tag","y","x","frame"],"units":{"x":"um"},"rows":[["a",1,2.5,3]]}"#
                .as_bytes(),
        )
        .unwrap();
        assert_eq!(
            (t.rows[0].frame, t.rows[0].x_nm, t.rows[0].y_nm),
            (3, 2500.0, 1.0)
        );
    }

    #[test]
    fn serde_names_are_the_column_names() {
        let v = serde_json::to_value(Localization::new(3, 1.0, 2.0, 3.0)).unwrap();
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut names: Vec<&str> = COLUMNS
            .iter()
            .map(|c| c.name)
            .filter(|n| *n != "id")
            .collect();
        keys.sort_unstable();
        names.sort_unstable();
        assert_eq!(keys, names);
        assert!(v["sigma1"].is_null());
        let back: Localization = serde_json::from_value(v).unwrap();
        assert!(back.sigma1_nm.is_nan() && back.z_nm == 3.0);
    }

    #[test]
    fn format_names_and_sniffing() {
        assert_eq!("CSV".parse::<TableFormat>().unwrap(), TableFormat::Csv);
        assert_eq!("jsonl".parse::<TableFormat>().unwrap(), TableFormat::Ndjson);
        assert!(matches!(
            "xls".parse::<TableFormat>(),
            Err(TableError::UnknownFormat(_))
        ));
        assert_eq!(
            TableFormat::from_path(Path::new("a/b.NDJSON")),
            Some(TableFormat::Ndjson)
        );
        assert_eq!(TableFormat::from_path(Path::new("a/b.txt")), None);
        let t = sample();
        for f in [TableFormat::Csv, TableFormat::Json, TableFormat::Ndjson] {
            let mut buf = Vec::new();
            write(&t, &mut buf, f).unwrap();
            assert_eq!(sniff_format(std::str::from_utf8(&buf).unwrap()), f);
        }
    }

    #[test]
    fn atomic_write_and_read_path() {
        let dir = tempfile::tempdir().unwrap();
        let t = sample();
        for f in [TableFormat::Csv, TableFormat::Json, TableFormat::Ndjson] {
            // Known extension, and an unknown one that must be sniffed.
            for name in [format!("locs.{}", f.extension()), format!("locs-{f}.txt")] {
                let p = dir.path().join(name);
                write_path(&t, &p, f).unwrap();
                let back = read_path(&p).unwrap();
                assert_eq!(back.rows.len(), t.rows.len());
                assert!(within_ulps(back.rows[3].x_nm, t.rows[3].x_nm, 1));
            }
        }
        // Overwrite in place, then a failing write: the old content stays and no temp file is left.
        let p = dir.path().join("locs.csv");
        write_path(&LocTable::new(t.rows[..2].to_vec()), &p, TableFormat::Csv).unwrap();
        let before = std::fs::read(&p).unwrap();
        let err = write_atomic(&p, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("boom"))
        });
        assert!(err.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), before);
        let mut names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names.len(), 6, "{names:?}");
        assert!(
            names.iter().all(|n| !n.starts_with(".ckm-tmp")),
            "{names:?}"
        );
        assert!(matches!(
            read_path(&dir.path().join("missing.csv")),
            Err(TableError::File { .. })
        ));
    }

    #[test]
    fn truth_csv_round_trip_and_format() {
        let rows: Vec<TruthRow> = (0..10u32)
            .map(|i| TruthRow {
                frame: i / 3,
                x_nm: 100.0 * f64::from(i) + 0.125,
                y_nm: -1.0 / f64::from(i + 1),
                z_nm: 250.0 - f64::from(i),
                photons: 5000.0 + f64::from(i) / 3.0,
                background: 12.5,
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("truth.csv");
        write_truth_csv(&p, &rows).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("frame,x_nm,y_nm,z_nm,photons,background")
        );
        assert!(lines
            .next()
            .unwrap()
            .starts_with("1,0.125,-1,250,5000,12.5"));
        assert_eq!(read_truth_csv(&p).unwrap(), rows);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        // Other column order, quoted headers, extra column, no z.
        let t = read_truth("\"y_nm\",\"frame\",\"x_nm\",\"extra\"\n2,7,1,x\n".as_bytes()).unwrap();
        assert_eq!(
            (t[0].frame, t[0].x_nm, t[0].y_nm, t[0].z_nm),
            (6, 1.0, 2.0, 0.0)
        );
        assert!(t[0].photons.is_nan());
        let e = read_truth("frame,x_nm,y_nm\n0,1,2\n".as_bytes()).unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
        assert!(matches!(
            read_truth("frame,x_nm\n1,2\n".as_bytes()),
            Err(TableError::MissingColumn("y_nm"))
        ));
    }
}
