//! The simulator's ground truth, `truth.csv` ([`TruthRow`]): header
//! `frame,x_nm,y_nm,z_nm,photons,background`, frame 1-based in the file and 0-based in memory. Scoring reads
//! it back ([`read_truth_csv`]).

use std::fmt::Write as _;
use std::io::{self, Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::read::{parse_cell, read_csv_records};
#[cfg(doc)]
use super::read_csv;
use super::row::integer_in;
use super::write::{push_f64, NonFinite};
use super::{write_atomic, TableError};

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
