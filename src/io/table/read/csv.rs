//! CSV reading: a line splitter with RFC 4180 quoting, a line reader that reuses its buffer and accepts a
//! byte-order mark and CRLF, and the ThunderSTORM-style table reader built on them (also used for
//! `truth.csv`).

use std::io::{BufRead, BufReader, Read};

use super::{apply, resolve_headers, template, LocTable, Location, TableError};

/// Splits CSV lines into fields (RFC 4180 quoting within one line), reusing its buffers.
#[derive(Default)]
pub(in crate::io::table) struct CsvSplitter {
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

    /// Number of fields in the last line split.
    pub(in crate::io::table) fn len(&self) -> usize {
        self.spans.len()
    }

    /// Field `i` of the last line split, unquoted (`""` past the end).
    pub(in crate::io::table) fn get(&self, i: usize) -> &str {
        self.spans
            .get(i)
            .and_then(|&(a, b)| self.buf.get(a..b))
            .unwrap_or("")
    }
}

/// Yields the non-blank lines of a text stream with their 1-based line numbers, reusing one buffer; strips
/// a UTF-8 byte-order mark and line ends.
pub(super) struct Lines<R: Read> {
    r: BufReader<R>,
    raw: Vec<u8>,
    lineno: usize,
}

impl<R: Read> Lines<R> {
    pub(super) fn new(reader: R) -> Self {
        Self {
            r: BufReader::new(reader),
            raw: Vec::with_capacity(512),
            lineno: 0,
        }
    }

    /// The next non-blank line and its location; `None` at the end.
    pub(super) fn next_line(&mut self) -> Result<Option<(&str, Location)>, TableError> {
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
pub(in crate::io::table) fn read_csv_records<R: Read, H>(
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
pub(in crate::io::table) fn parse_cell(
    s: &str,
    at: Location,
    column: &str,
) -> Result<Option<f64>, TableError> {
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
