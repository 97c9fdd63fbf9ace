//! [`TableFormat`]: the three table formats by name, extension and media type, and [`sniff_format`] to
//! detect the format of a file whose name does not tell.

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::TableError;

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
