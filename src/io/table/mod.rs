//! The localisation table: one row type, one column list, three file formats (CSV, JSON, NDJSON), and the
//! simulator's ground-truth file.
//!
//! # Columns
//! [`COLUMNS`] is the single list of columns, in file order, with each column's short `name` (JSON / NDJSON key,
//! Python DataFrame column), its ThunderSTORM CSV `header` text (exactly as in `docs/conventions.md`, e.g.
//! `"x [nm]"`) and its `unit` (`"nm"`, `"e-"`, `"e-/px"`, or `""` for dimensionless). Every writer and reader
//! here is driven by that list, and so should the OpenAPI schema and the clients be. One row is a
//! [`Localization`]; its `status` column holds a [`RowStatus`] code.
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
//! Every format is written by one [`TableWriter`], chosen by a [`TableFormat`] value, and read by
//! [`read`] / [`read_path`] (tolerant of column order, extra columns, ThunderSTORM's 2D files; see
//! `read/mod.rs`). Files: `columns.rs` (the column list), `row.rs` ([`Localization`], [`LocTable`]),
//! `status.rs` ([`RowStatus`]), `format.rs` ([`TableFormat`], detection), `write.rs`, `read/` (CSV, JSON,
//! NDJSON), `truth.rs` (the simulator's `truth.csv`), `error.rs`.
//!
//! All file writes are atomic ([`write_atomic`]): a temporary file in the target's directory is written,
//! synced and renamed over the target, so readers never see a half-written table.

mod columns;
mod error;
mod format;
mod read;
mod row;
mod status;
mod truth;
mod write;

#[cfg(test)]
mod tests;

pub use columns::{column, Column, Field, Quantity, COLUMNS};
pub use error::{Location, TableError};
pub use format::{sniff_format, TableFormat};
pub use read::{read, read_csv, read_json, read_ndjson, read_path};
pub use row::{LocTable, Localization};
pub use status::RowStatus;
pub use truth::{read_truth, read_truth_csv, write_truth, write_truth_csv, TruthRow, TRUTH_HEADER};
pub use write::{write, write_atomic, write_path, write_with_extra, TableWriter};
