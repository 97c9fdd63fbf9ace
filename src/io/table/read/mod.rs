//! Reading localisation tables, tolerant of what other tools write, so files from ThunderSTORM itself load:
//!
//! - column order is free and extra columns are ignored;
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
//! This file resolves input columns to [`Field`]s (shared by all formats) and picks the reader;
//! `csv.rs` and `json.rs` parse.

use std::io::Read;
use std::path::Path;

use super::{
    sniff_format, Field, LocTable, Localization, Location, Quantity, TableError, TableFormat,
    COLUMNS,
};

mod csv;
mod json;

pub use csv::read_csv;
pub(super) use csv::{parse_cell, read_csv_records};
pub use json::{read_json, read_ndjson};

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

/// Reads a table in `format`.
pub fn read<R: Read>(reader: R, format: TableFormat) -> Result<LocTable, TableError> {
    match format {
        TableFormat::Csv => read_csv(reader),
        TableFormat::Json => read_json(reader),
        TableFormat::Ndjson => read_ndjson(reader),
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
