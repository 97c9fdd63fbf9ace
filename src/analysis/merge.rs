//! Blink merging: the localisations of one emitter in consecutive frames (allowing `max_gap_frames` dark
//! frames) are linked into one event and replaced by one row.
//!
//! **Linking.** Frames are processed in order. A localisation may join an *active* event (one seen within
//! the last `max_gap_frames + 1` frames) if it passes the gate:
//! - default (`max_distance_nm = None`): the Mahalanobis distance to the event's precision-weighted mean,
//!   `Σₐ Δₐ² / (σ̄ₐ² + σₐ²)` over x, y (and z when the table has axial uncertainties), is at most the 99.9 %
//!   point of χ² (16.27 with 3 degrees of freedom, 13.82 with 2), where σ̄ is the event mean's uncertainty;
//! - with `max_distance_nm = D`: the lateral distance is at most D (and z passes a 1-D 99.9 % gate when
//!   the table has axial uncertainties).
//!
//! Within a frame, candidate (localisation, event) pairs are taken greedily by increasing distance, so each
//! event gets at most one localisation per frame. Unlinked localisations start new events.
//!
//! **Merged row.** x, y, z are the precision-weighted means (weights 1/σ² per axis) and the uncertainties
//! `1/√Σ 1/σ²`, which stay calibrated when the inputs are; an axis whose uncertainty column is missing in
//! any row gets the plain mean and a NaN uncertainty. `intensity` is the sum, `frame` the first frame,
//! `status` the largest code; the other columns are means of their finite values. Each event's length in
//! frames (last − first + 1) and its number of localisations are returned alongside.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::io::table::Localization;

/// χ² 99.9 % points with 1, 2 and 3 degrees of freedom.
const CHI2_999: [f64; 3] = [10.828, 13.816, 16.266];

/// Errors of merging.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MergeError {
    /// A position is not finite.
    #[error("row {row} (1-based): {column} is not a finite number")]
    NonFinite {
        /// 1-based row.
        row: usize,
        /// Column name.
        column: &'static str,
    },
    /// The default gate needs lateral uncertainties.
    #[error(
        "the table has no lateral uncertainty column (uncertainty_x/_y or uncertainty_xy): give a \
         maximum linking distance instead"
    )]
    NoUncertainty,
    /// A parameter is out of range.
    #[error("parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Parameters of [`merge`] and [`link`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MergeParams {
    /// Lateral linking distance (nm); `None` = the χ² gate from the uncertainty columns.
    pub max_distance_nm: Option<f64>,
    /// Dark frames allowed inside one event.
    pub max_gap_frames: u32,
    /// Gate against the event's last localisation instead of its mean (tracking moving emitters).
    pub to_last: bool,
}

impl Default for MergeParams {
    fn default() -> Self {
        Self {
            max_distance_nm: None,
            max_gap_frames: 1,
            to_last: false,
        }
    }
}

/// The merged table.
#[derive(Debug, Clone, PartialEq)]
pub struct Merged {
    /// One row per event, sorted by first frame.
    pub rows: Vec<Localization>,
    /// Length of each event in frames (last − first + 1).
    pub n_frames: Vec<u32>,
    /// Localisations of each event.
    pub n_locs: Vec<u32>,
    /// The event (index into `rows`) of each input row.
    pub event_of: Vec<u32>,
}

fn positive(v: f64) -> Option<f64> {
    (v.is_finite() && v > 0.0).then_some(v)
}

/// Per-axis uncertainties of every row (NaN where missing) and whether each axis is complete.
fn sigmas(rows: &[Localization]) -> (Vec<[f64; 3]>, [bool; 3]) {
    let s: Vec<[f64; 3]> = rows
        .iter()
        .map(|r| {
            let l = positive(r.uncertainty_xy_nm);
            [
                positive(r.uncertainty_x_nm).or(l).unwrap_or(f64::NAN),
                positive(r.uncertainty_y_nm).or(l).unwrap_or(f64::NAN),
                positive(r.uncertainty_z_nm).unwrap_or(f64::NAN),
            ]
        })
        .collect();
    let complete = std::array::from_fn(|a| !s.is_empty() && s.iter().all(|v| v[a].is_finite()));
    (s, complete)
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let k = ((v.len() - 1) as f64 * q).round() as usize;
    *v.select_nth_unstable_by(k, f64::total_cmp).1
}

/// An event being built.
struct Active {
    id: u32,
    last_frame: u32,
    /// Σ 1/σ² and Σ x/σ² per axis (weights 1 where σ is missing).
    w: [f64; 3],
    wx: [f64; 3],
    last: [f64; 3],
}

impl Active {
    fn mean(&self) -> [f64; 3] {
        std::array::from_fn(|a| self.wx[a] / self.w[a])
    }
    fn add(&mut self, p: [f64; 3], s: [f64; 3], frame: u32) {
        for a in 0..3 {
            let w = if s[a].is_finite() {
                1.0 / (s[a] * s[a])
            } else {
                1.0
            };
            self.w[a] += w;
            self.wx[a] += w * p[a];
        }
        self.last = p;
        self.last_frame = frame;
    }
}

/// Links the rows into events (module docs): the event of each row, and the number of events.
///
/// # Errors
/// [`MergeError::NonFinite`], [`MergeError::NoUncertainty`], [`MergeError::InvalidParameter`].
pub fn link(rows: &[Localization], p: &MergeParams) -> Result<(Vec<u32>, usize), MergeError> {
    for (i, r) in rows.iter().enumerate() {
        for (v, column) in [(r.x_nm, "x"), (r.y_nm, "y"), (r.z_nm, "z")] {
            if !v.is_finite() {
                return Err(MergeError::NonFinite { row: i + 1, column });
            }
        }
    }
    if let Some(d) = p.max_distance_nm {
        if !(d.is_finite() && d > 0.0) {
            return Err(MergeError::InvalidParameter {
                name: "max_distance_nm",
                reason: format!("must be > 0, got {d}"),
            });
        }
    }
    let (sig, complete) = sigmas(rows);
    let lat_known: Vec<f64> = sig
        .iter()
        .flat_map(|s| [s[0], s[1]])
        .filter(|v| v.is_finite())
        .collect();
    if p.max_distance_nm.is_none() && lat_known.is_empty() && !rows.is_empty() {
        return Err(MergeError::NoUncertainty);
    }
    let med_lat = percentile(lat_known.clone(), 0.5);
    let use_z = complete[2];
    let chi2 = if use_z { CHI2_999[2] } else { CHI2_999[1] };
    let cell = match p.max_distance_nm {
        Some(d) => d,
        None => (chi2 * 2.0).sqrt() * percentile(lat_known, 0.99).max(1e-3),
    };
    let lat = |s: f64| if s.is_finite() { s } else { med_lat };

    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.sort_by_key(|&i| (rows[i].frame, i));
    let mut event_of = vec![u32::MAX; rows.len()];
    let mut active: Vec<Active> = Vec::new();
    let mut n_events = 0u32;
    let mut start = 0;
    let key = |p: &[f64; 3]| ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64);
    let mut cand: Vec<(f64, usize, usize)> = Vec::new();
    while start < order.len() {
        let f = rows[order[start]].frame;
        let end = start + order[start..].partition_point(|&i| rows[i].frame == f);
        let group = &order[start..end];
        active
            .retain(|e| u64::from(e.last_frame) + u64::from(p.max_gap_frames) + 1 >= u64::from(f));
        let mut hash: HashMap<(i64, i64), Vec<usize>> = HashMap::with_capacity(active.len());
        for (k, e) in active.iter().enumerate() {
            let at = if p.to_last { e.last } else { e.mean() };
            hash.entry(key(&at)).or_default().push(k);
        }
        cand.clear();
        for (gi, &i) in group.iter().enumerate() {
            let r = &rows[i];
            let q = [r.x_nm, r.y_nm, r.z_nm];
            let (kx, ky) = key(&q);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let Some(list) = hash.get(&(kx + dx, ky + dy)) else {
                        continue;
                    };
                    for &k in list {
                        let e = &active[k];
                        let m = if p.to_last { e.last } else { e.mean() };
                        let d: [f64; 3] = std::array::from_fn(|a| q[a] - m[a]);
                        let zgate = |cost: f64| -> Option<f64> {
                            if !use_z {
                                return Some(cost);
                            }
                            let ez = if p.to_last {
                                sig[i][2] * sig[i][2]
                            } else {
                                1.0 / e.w[2]
                            };
                            let z2 = d[2] * d[2] / (ez + sig[i][2] * sig[i][2]);
                            Some(cost + z2)
                        };
                        let cost = match p.max_distance_nm {
                            Some(dmax) => {
                                let l2 = d[0] * d[0] + d[1] * d[1];
                                if l2 > dmax * dmax {
                                    continue;
                                }
                                match zgate(0.0) {
                                    Some(z2) if z2 <= CHI2_999[0] => l2 / (dmax * dmax),
                                    _ => continue,
                                }
                            }
                            None => {
                                let mut c2 = 0.0;
                                for a in 0..2 {
                                    let si = lat(sig[i][a]);
                                    let ev = if p.to_last { si * si } else { 1.0 / e.w[a] };
                                    c2 += d[a] * d[a] / (ev + si * si);
                                }
                                match zgate(c2) {
                                    Some(c) if c <= chi2 => c,
                                    _ => continue,
                                }
                            }
                        };
                        cand.push((cost, gi, k));
                    }
                }
            }
        }
        cand.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut loc_taken: Vec<Option<usize>> = vec![None; group.len()];
        let mut evt_taken = vec![false; active.len()];
        for &(_, gi, k) in &cand {
            if loc_taken[gi].is_some() || evt_taken[k] {
                continue;
            }
            loc_taken[gi] = Some(k);
            evt_taken[k] = true;
            event_of[group[gi]] = active[k].id;
        }
        for (gi, &i) in group.iter().enumerate() {
            let r = &rows[i];
            let q = [r.x_nm, r.y_nm, r.z_nm];
            let s = [lat(sig[i][0]), lat(sig[i][1]), sig[i][2]];
            if let Some(k) = loc_taken[gi] {
                active[k].add(q, s, f);
            } else {
                let mut e = Active {
                    id: n_events,
                    last_frame: f,
                    w: [0.0; 3],
                    wx: [0.0; 3],
                    last: q,
                };
                e.add(q, s, f);
                event_of[i] = n_events;
                n_events += 1;
                active.push(e);
            }
        }
        start = end;
    }
    Ok((event_of, n_events as usize))
}

/// Merges the blinks of `rows` (module docs).
///
/// # Errors
/// As [`link`].
pub fn merge(rows: &[Localization], p: &MergeParams) -> Result<Merged, MergeError> {
    let (event_of, n_events) = link(rows, p)?;
    let (sig, complete) = sigmas(rows);
    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.sort_by_key(|&i| (event_of[i], rows[i].frame));
    let mut out = Vec::with_capacity(n_events);
    let mut n_frames = Vec::with_capacity(n_events);
    let mut n_locs = Vec::with_capacity(n_events);
    let mut first_frames = Vec::with_capacity(n_events);
    let mut start = 0;
    while start < order.len() {
        let e = event_of[order[start]];
        let end = start + order[start..].partition_point(|&i| event_of[i] == e);
        let members = &order[start..end];
        let first = &rows[members[0]];
        let last_frame = members
            .iter()
            .map(|&i| rows[i].frame)
            .max()
            .unwrap_or(first.frame);
        let mut loc = Localization::new(first.frame, 0.0, 0.0, 0.0);
        let mut unc = [f64::NAN; 3];
        let mut pos = [0.0; 3];
        for a in 0..3 {
            let val = |i: usize| [rows[i].x_nm, rows[i].y_nm, rows[i].z_nm][a];
            if complete[a] {
                let (w, wx) = members.iter().fold((0.0, 0.0), |(w, wx), &i| {
                    let wi = 1.0 / (sig[i][a] * sig[i][a]);
                    (w + wi, wx + wi * val(i))
                });
                pos[a] = wx / w;
                unc[a] = 1.0 / w.sqrt();
            } else {
                pos[a] = members.iter().map(|&i| val(i)).sum::<f64>() / members.len() as f64;
            }
        }
        loc.x_nm = pos[0];
        loc.y_nm = pos[1];
        loc.z_nm = pos[2];
        loc.uncertainty_x_nm = unc[0];
        loc.uncertainty_y_nm = unc[1];
        loc.uncertainty_z_nm = unc[2];
        loc.uncertainty_xy_nm = ((unc[0] * unc[0] + unc[1] * unc[1]) / 2.0).sqrt();
        let finite_mean = |get: &dyn Fn(&Localization) -> f64| {
            let (s, n) = members
                .iter()
                .map(|&i| get(&rows[i]))
                .filter(|v| v.is_finite())
                .fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
            if n == 0 {
                f64::NAN
            } else {
                s / n as f64
            }
        };
        let (isum, ifinite) = members
            .iter()
            .map(|&i| rows[i].intensity)
            .filter(|v| v.is_finite())
            .fold((0.0, false), |(s, _), v| (s + v, true));
        loc.intensity = if ifinite { isum } else { f64::NAN };
        loc.sigma1_nm = finite_mean(&|r| r.sigma1_nm);
        loc.sigma2_nm = finite_mean(&|r| r.sigma2_nm);
        loc.offset = finite_mean(&|r| r.offset);
        loc.bkgstd = finite_mean(&|r| r.bkgstd);
        loc.chi2 = finite_mean(&|r| r.chi2);
        loc.disparity_nm = finite_mean(&|r| r.disparity_nm);
        loc.status = members.iter().map(|&i| rows[i].status).max().unwrap_or(0);
        out.push(loc);
        n_frames.push(last_frame - first.frame + 1);
        n_locs.push(members.len() as u32);
        first_frames.push((first.frame, e));
        start = end;
    }
    // Events are numbered in order of their first frame already; keep that order.
    let mut idx: Vec<usize> = (0..out.len()).collect();
    idx.sort_by_key(|&k| first_frames[k]);
    let mut new_of_old = vec![0u32; out.len()];
    for (new, &old) in idx.iter().enumerate() {
        new_of_old[old] = new as u32;
    }
    // `out` is indexed by event id order (events are 0..n contiguous), so map through it.
    let event_index: Vec<u32> = event_of.iter().map(|&e| new_of_old[e as usize]).collect();
    Ok(Merged {
        rows: idx.iter().map(|&k| out[k].clone()).collect(),
        n_frames: idx.iter().map(|&k| n_frames[k]).collect(),
        n_locs: idx.iter().map(|&k| n_locs[k]).collect(),
        event_of: event_index,
    })
}
