//! The column set of the localisation table: which [`Field`] each column holds, its JSON name, CSV
//! header, unit and [`Quantity`] (which decides the units a reader accepts). [`COLUMNS`] is the one list that
//! every reader and writer follows.

use serde::{Deserialize, Serialize};

#[cfg(doc)]
use super::Localization;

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

/// The columns of the localisation table, in file order (see `docs/conventions.md`).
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
