//! Writing localisation tables: [`TableWriter`] streams a table in any [`TableFormat`] (the CLI, the
//! service and the pipeline's sinks pick the format with one value), [`write`] writes a whole [`LocTable`],
//! [`write_path`] a file, atomically. Numbers are printed in shortest round-trip form, never with an
//! exponent; non-finite numbers are `NaN` / `Infinity` in CSV and `null` in JSON.

use std::fmt::Write as _;
use std::io::{self, Write};
use std::path::Path;

use serde_json::Value;

use super::{Column, Field, LocTable, Localization, TableError, TableFormat, COLUMNS};

/// How non-finite numbers are spelled.
#[derive(Clone, Copy)]
pub(super) enum NonFinite {
    /// `NaN`, `Infinity`, `-Infinity` (Java's `Double.parseDouble`, Rust's `f64::from_str`).
    Java,
    /// `null` (JSON).
    Null,
}

/// Appends `v` in shortest round-trip form (no exponent).
pub(super) fn push_f64(buf: &mut String, v: f64, style: NonFinite) {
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

/// Streaming writer of a localisation table in any [`TableFormat`]: `new` writes the head, `write_row`
/// one localisation per call, `finish` closes the table. One line buffer is reused, so rows allocate
/// nothing. Wrap files in a `BufWriter`.
///
/// - CSV: header line `"id","frame","x [nm]",...,"status"`, then one line per row, frame 1-based;
/// - JSON: `{"columns":[...],"units":{...},"rows":[` … `],"metadata":…}`, one row per line, frame 0-based;
/// - NDJSON: one object per line, keys = column names, frame 0-based; no head.
pub struct TableWriter<W: Write> {
    out: W,
    format: TableFormat,
    line: String,
    rows: u64,
    /// Names of extra numeric columns written after [`COLUMNS`] (see [`TableWriter::with_extra`]).
    extra: Vec<String>,
}

impl<W: Write> TableWriter<W> {
    /// Starts a table in `format` on `out`, writing the CSV header line or the JSON head (NDJSON has none).
    ///
    /// # Errors
    /// I/O errors of `out`.
    pub fn new(out: W, format: TableFormat) -> io::Result<Self> {
        Self::with_extra(out, format, &[])
    }

    /// As [`TableWriter::new`], with extra dimensionless numeric columns `extra` after the standard ones
    /// (CSV header and JSON key = the name; readers of CKM tables ignore them). Rows are then written
    /// with [`TableWriter::write_row_extra`].
    ///
    /// # Errors
    /// I/O errors of `out`.
    pub fn with_extra(mut out: W, format: TableFormat, extra: &[&str]) -> io::Result<Self> {
        let mut line = String::with_capacity(512);
        match format {
            TableFormat::Csv => {
                let headers = COLUMNS
                    .iter()
                    .map(|c| c.header)
                    .chain(extra.iter().copied());
                for (i, h) in headers.enumerate() {
                    if i > 0 {
                        line.push(',');
                    }
                    line.push('"');
                    line.push_str(h);
                    line.push('"');
                }
                line.push('\n');
                out.write_all(line.as_bytes())?;
            }
            TableFormat::Json => {
                let names: Vec<&str> = COLUMNS
                    .iter()
                    .map(|c| c.name)
                    .chain(extra.iter().copied())
                    .collect();
                let units: serde_json::Map<String, Value> = COLUMNS
                    .iter()
                    .map(|c| (c.name.to_owned(), Value::from(c.unit)))
                    .chain(extra.iter().map(|n| ((*n).to_owned(), Value::from(""))))
                    .collect();
                out.write_all(b"{\"columns\":")?;
                serde_json::to_writer(&mut out, &names)?;
                out.write_all(b",\n\"units\":")?;
                serde_json::to_writer(&mut out, &units)?;
                out.write_all(b",\n\"rows\":[")?;
            }
            TableFormat::Ndjson => {}
        }
        Ok(Self {
            out,
            format,
            line,
            rows: 0,
            extra: extra.iter().map(|n| (*n).to_owned()).collect(),
        })
    }

    /// The format being written.
    pub fn format(&self) -> TableFormat {
        self.format
    }

    /// Number of rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Writes one localisation with 1-based row `id` (CSV line, JSON row `[id, frame, x, ...]` or NDJSON
    /// object).
    ///
    /// # Errors
    /// I/O errors of the inner writer.
    pub fn write_row(&mut self, loc: &Localization, id: u64) -> io::Result<()> {
        self.write_row_extra(loc, id, &[])
    }

    /// Writes one localisation with the values of the extra columns (one per name given to
    /// [`TableWriter::with_extra`]; missing values are written as non-finite).
    ///
    /// # Errors
    /// I/O errors of the inner writer.
    pub fn write_row_extra(
        &mut self,
        loc: &Localization,
        id: u64,
        extra: &[f64],
    ) -> io::Result<()> {
        let value = |k: usize| extra.get(k).copied().unwrap_or(f64::NAN);
        let line = &mut self.line;
        line.clear();
        match self.format {
            TableFormat::Csv => {
                for (i, c) in COLUMNS.iter().enumerate() {
                    if i > 0 {
                        line.push(',');
                    }
                    push_cell(line, c, loc, id, 1, NonFinite::Java);
                }
                for k in 0..self.extra.len() {
                    line.push(',');
                    push_f64(line, value(k), NonFinite::Java);
                }
                line.push('\n');
            }
            TableFormat::Json => {
                line.push_str(if self.rows == 0 { "\n[" } else { ",\n[" });
                for (i, c) in COLUMNS.iter().enumerate() {
                    if i > 0 {
                        line.push(',');
                    }
                    push_cell(line, c, loc, id, 0, NonFinite::Null);
                }
                for k in 0..self.extra.len() {
                    line.push(',');
                    push_f64(line, value(k), NonFinite::Null);
                }
                line.push(']');
            }
            TableFormat::Ndjson => {
                line.push('{');
                for (i, c) in COLUMNS.iter().enumerate() {
                    if i > 0 {
                        line.push(',');
                    }
                    line.push('"');
                    line.push_str(c.name);
                    line.push_str("\":");
                    push_cell(line, c, loc, id, 0, NonFinite::Null);
                }
                for (k, name) in self.extra.iter().enumerate() {
                    line.push_str(",\"");
                    line.push_str(name);
                    line.push_str("\":");
                    push_f64(line, value(k), NonFinite::Null);
                }
                line.push_str("}\n");
            }
        }
        self.rows += 1;
        self.out.write_all(self.line.as_bytes())
    }

    /// Ends the table, flushes and returns the inner writer. JSON closes its rows and writes `metadata`;
    /// CSV and NDJSON have no place for metadata and ignore it (callers write it to a `.json` sidecar).
    ///
    /// # Errors
    /// I/O errors of the inner writer.
    pub fn finish(mut self, metadata: &Value) -> io::Result<W> {
        if self.format == TableFormat::Json {
            self.out.write_all(b"\n],\n\"metadata\":")?;
            serde_json::to_writer(&mut self.out, metadata)?;
            self.out.write_all(b"}\n")?;
        }
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Writes `table` in `format` (JSON with its metadata; CSV and NDJSON without).
///
/// # Errors
/// I/O errors of `out`.
pub fn write<W: Write>(table: &LocTable, out: W, format: TableFormat) -> io::Result<()> {
    let mut w = TableWriter::new(out, format)?;
    for (i, loc) in table.rows.iter().enumerate() {
        w.write_row(loc, i as u64 + 1)?;
    }
    w.finish(&table.metadata).map(drop)
}

/// Writes `table` in `format` with extra numeric columns after the standard ones (`(name, one value per
/// row)`), JSON with its metadata.
///
/// # Errors
/// I/O errors of `out`.
pub fn write_with_extra<W: Write>(
    table: &LocTable,
    out: W,
    format: TableFormat,
    extra: &[(&str, Vec<f64>)],
) -> io::Result<()> {
    let names: Vec<&str> = extra.iter().map(|(n, _)| *n).collect();
    let mut w = TableWriter::with_extra(out, format, &names)?;
    let mut vals = vec![f64::NAN; extra.len()];
    for (i, loc) in table.rows.iter().enumerate() {
        for (k, (_, v)) in extra.iter().enumerate() {
            vals[k] = v.get(i).copied().unwrap_or(f64::NAN);
        }
        w.write_row_extra(loc, i as u64 + 1, &vals)?;
    }
    w.finish(&table.metadata).map(drop)
}

pub use crate::util::write_atomic_with as write_atomic;

/// Writes `table` to `path` in `format`, atomically ([`write_atomic`]).
pub fn write_path(table: &LocTable, path: &Path, format: TableFormat) -> Result<(), TableError> {
    write_atomic(path, |w| write(table, w, format)).map_err(|source| TableError::File {
        path: path.to_owned(),
        source,
    })
}
