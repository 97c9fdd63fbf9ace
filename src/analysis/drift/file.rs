//! Drift files: CKM's `drift.csv` (header `frame,dx_nm,dy_nm,dz_nm`, one row per frame, frame 1-based,
//! nm) and Picasso's `_drift.txt` (one line per frame, `dx dy` in camera pixels, space separated).

use std::fmt::Write as _;

use super::{Drift, DriftError};

/// The header line of `drift.csv`.
pub const DRIFT_CSV_HEADER: &str = "frame,dx_nm,dy_nm,dz_nm";

/// `drift.csv` text: the header, then one line per frame (1-based) with the drift in nm.
pub fn write_drift_csv(drift: &Drift) -> String {
    let mut s = String::with_capacity(32 * drift.n_frames() + 32);
    s.push_str(DRIFT_CSV_HEADER);
    s.push('\n');
    for f in 0..drift.n_frames() {
        let d = drift.at(f);
        let _ = writeln!(s, "{},{:.4},{:.4},{:.4}", f + 1, d[0], d[1], d[2]);
    }
    s
}

/// Parses `drift.csv` text. Frames must run 1, 2, 3, … without gaps or repeats, and every value must be
/// finite.
///
/// # Errors
/// [`DriftError::File`] naming the line and what is wrong.
pub fn parse_drift_csv(text: &str) -> Result<Drift, DriftError> {
    let mut lines = text
        .trim_start_matches('\u{feff}')
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines
        .next()
        .ok_or_else(|| DriftError::File("empty file".into()))?;
    let cols: Vec<String> = header
        .split(',')
        .map(|c| c.trim().trim_matches('"').to_ascii_lowercase())
        .collect();
    if cols != ["frame", "dx_nm", "dy_nm", "dz_nm"] {
        return Err(DriftError::File(format!(
            "line 1: header must be exactly {DRIFT_CSV_HEADER:?}, found {:?}",
            header.trim()
        )));
    }
    let mut d = Drift::default();
    for (i, line) in lines {
        let at = i + 1;
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != 4 {
            return Err(DriftError::File(format!(
                "line {at}: expected 4 fields, found {}",
                fields.len()
            )));
        }
        let frame: usize = fields[0].parse().map_err(|_| {
            DriftError::File(format!(
                "line {at}: frame {:?} is not an integer",
                fields[0]
            ))
        })?;
        let expected = d.n_frames() + 1;
        if frame != expected {
            return Err(DriftError::File(format!(
                "line {at}: frame {frame} where {expected} was expected (frames must be 1, 2, 3, … \
                 without gaps)"
            )));
        }
        let mut v = [0.0; 3];
        for (k, slot) in v.iter_mut().enumerate() {
            let x: f64 = fields[k + 1].parse().map_err(|_| {
                DriftError::File(format!("line {at}: {:?} is not a number", fields[k + 1]))
            })?;
            if !x.is_finite() {
                return Err(DriftError::File(format!("line {at}: {x} is not finite")));
            }
            *slot = x;
        }
        d.dx_nm.push(v[0]);
        d.dy_nm.push(v[1]);
        d.dz_nm.push(v[2]);
    }
    if d.n_frames() == 0 {
        return Err(DriftError::File("no frames after the header".into()));
    }
    Ok(d)
}

/// Picasso's `_drift.txt`: one line per frame, `dx dy` in camera pixels of `pixel_size_nm`, space
/// separated (Picasso subtracts it from its localisations the same way: `x − dx[frame]`).
pub fn picasso_drift_txt(drift: &Drift, pixel_size_nm: f64) -> String {
    let mut s = String::with_capacity(24 * drift.n_frames());
    for f in 0..drift.n_frames() {
        let d = drift.at(f);
        let _ = writeln!(s, "{:.6} {:.6}", d[0] / pixel_size_nm, d[1] / pixel_size_nm);
    }
    s
}
