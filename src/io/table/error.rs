//! [`TableError`], the one error type of table reading and writing, and the [`Location`] (line or row) an
//! input error names.

use std::fmt;
use std::io;
use std::path::PathBuf;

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
