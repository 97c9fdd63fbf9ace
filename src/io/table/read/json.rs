//! JSON-table and NDJSON reading: cells are numbers, `null` (NaN) or anything else (allowed only in extra
//! columns); columns resolve as for CSV headers, with a JSON table's `units` map applied.

use std::collections::BTreeMap;
use std::fmt;
use std::io::{BufReader, Read};

use serde::de::{self, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer};
use serde_json::Value;

use super::csv::Lines;
use super::{apply, resolve, resolve_headers, template, FieldSet, LocTable, Location, TableError};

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
