//! Scoring against ground truth, [`score`]: frame by frame, every truth emitter may be paired with at most
//! one localisation and vice versa. A pair is allowed when the lateral distance is ≤ `max_lateral_nm`
//! (default 250 nm) **and** |Δz| ≤ `max_axial_nm` (default 500 nm; `None` disables the axial gate). Among the
//! allowed pairs the assignment is optimal: it has the largest possible number of pairs and, among those, the
//! smallest total lateral distance. It is solved exactly with the Hungarian algorithm ([`Hungarian`],
//! O(n²m)) on each connected component of the gating graph, so dense frames split into small independent
//! problems.
//!
//! From the TP matched pairs, N_ref truth rows and N_test localisations:
//! - Jaccard J = 100·TP / (N_ref + N_test − TP) %, recall = 100·TP/N_ref %, precision = 100·TP/N_test %;
//! - lateral RMSE = √(mean(Δx² + Δy²)), axial RMSE = √(mean(Δz²)), biases = mean(Δx), mean(Δy), mean(Δz),
//!   with Δ = found − truth, all in nm;
//! - efficiency E = 100 − √((100 − J)² + (α·RMSE)²) %, α = 1 %/nm lateral and 0.5 %/nm axial (Sage et al.,
//!   Nat. Methods 2019). E is not clamped and may be negative.
//!
//! Optionally (`remove_lateral_offset`) a constant lateral offset is removed: the mean lateral difference of the
//! matched pairs is subtracted from the localisations, the matching is redone, and this repeats until the
//! offset moves by less than 0.001 nm (at most 10 times). The RMSE is then computed about the final mean
//! difference, which is reported as `lateral_offset_nm`; the biases stay the raw mean differences.
//!
//! Quantities with no data (e.g. RMSE with no match, recall with no truth) are NaN (JSON `null`).
//! Rows with non-finite x or y never match but count in N_ref / N_test.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::grid::Grid;
use super::{non_negative_finite, positive_finite, Hungarian, ScoreError};
use crate::io::table::{Localization, TruthRow};

/// Parameters of [`score`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreParams {
    /// Lateral gate (nm): pairs further apart laterally never match. Default 250.
    pub max_lateral_nm: f64,
    /// Axial gate (nm): pairs with |Δz| above it never match; `None` = no axial gate. Default 500.
    pub max_axial_nm: Option<f64>,
    /// Weight of the lateral RMSE in the lateral efficiency (%/nm). Default 1.
    pub alpha_lateral_per_nm: f64,
    /// Weight of the axial RMSE in the axial efficiency (%/nm). Default 0.5.
    pub alpha_axial_per_nm: f64,
    /// Remove a constant lateral offset before computing the RMSE (see module docs). Default false.
    pub remove_lateral_offset: bool,
}

impl Default for ScoreParams {
    fn default() -> Self {
        Self {
            max_lateral_nm: 250.0,
            max_axial_nm: Some(500.0),
            alpha_lateral_per_nm: 1.0,
            alpha_axial_per_nm: 0.5,
            remove_lateral_offset: false,
        }
    }
}

impl ScoreParams {
    /// Checks that gates are finite and positive and weights finite and non-negative.
    pub fn validate(&self) -> Result<(), ScoreError> {
        positive_finite("max_lateral_nm", self.max_lateral_nm)?;
        if let Some(a) = self.max_axial_nm {
            positive_finite("max_axial_nm", a)?;
        }
        non_negative_finite("alpha_lateral_per_nm", self.alpha_lateral_per_nm)?;
        non_negative_finite("alpha_axial_per_nm", self.alpha_axial_per_nm)
    }
}

/// One matched pair: indices into the truth and found slices and the differences found − truth (nm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MatchPair {
    /// Index into the truth slice.
    pub truth: usize,
    /// Index into the found slice.
    pub found: usize,
    /// x(found) − x(truth) (nm), before any offset removal.
    pub dx_nm: f64,
    /// y(found) − y(truth) (nm), before any offset removal.
    pub dy_nm: f64,
    /// z(found) − z(truth) (nm).
    pub dz_nm: f64,
}

/// Result of [`score`]; percentages in %, lengths in nm, NaN where undefined.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScoreReport {
    /// Jaccard index TP/(N_ref + N_test − TP) (%).
    pub jaccard: f64,
    /// TP/N_ref (%).
    pub recall: f64,
    /// TP/N_test (%).
    pub precision: f64,
    /// √(mean(Δx² + Δy²)) over matched pairs (nm), about the removed offset if any.
    pub rmse_lateral_nm: f64,
    /// √(mean(Δz²)) over matched pairs (nm).
    pub rmse_axial_nm: f64,
    /// mean(Δx), found − truth (nm).
    pub bias_x_nm: f64,
    /// mean(Δy), found − truth (nm).
    pub bias_y_nm: f64,
    /// mean(Δz), found − truth (nm).
    pub bias_z_nm: f64,
    /// 100 − √((100 − J)² + (α_lat·RMSE_lat)²) (%).
    pub efficiency_lateral: f64,
    /// 100 − √((100 − J)² + (α_ax·RMSE_ax)²) (%).
    pub efficiency_axial: f64,
    /// Number of matched pairs (TP).
    pub matched: usize,
    /// Number of truth rows (N_ref).
    pub n_truth: usize,
    /// Number of localisations (N_test).
    pub n_found: usize,
    /// Truth rows left unmatched (FN).
    pub false_negatives: usize,
    /// Localisations left unmatched (FP).
    pub false_positives: usize,
    /// The constant lateral offset [x, y] removed before the RMSE (nm), if requested.
    pub lateral_offset_nm: Option<[f64; 2]>,
    /// The parameters used.
    pub params: ScoreParams,
    /// The matched pairs, sorted by truth index (not serialised; for per-depth analyses).
    #[serde(skip_serializing)]
    pub pairs: Vec<MatchPair>,
}

/// Offset-removal iteration limits.
const OFFSET_MAX_ITERATIONS: usize = 10;
const OFFSET_TOLERANCE_NM: f64 = 1e-3;

/// Buffers reused across frames / components by the matcher.
#[derive(Default)]
struct MatchScratch {
    hungarian: Hungarian,
    parent: Vec<usize>,
    edges: Vec<(usize, usize, usize, f64)>,
    col_of: Vec<usize>,
    cols: Vec<usize>,
    rows: Vec<usize>,
    cost: Vec<f64>,
    assignment: Vec<Option<usize>>,
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// Optimal gated matching of `truth` to `found` shifted by −`shift` (nm); pairs sorted by truth index.
fn match_pairs(
    truth: &[TruthRow],
    found: &[Localization],
    grid: &Grid,
    shift: [f64; 2],
    params: &ScoreParams,
    s: &mut MatchScratch,
    out: &mut Vec<MatchPair>,
) -> Result<(), ScoreError> {
    out.clear();
    let nt = truth.len();
    let gate = params.max_lateral_nm;
    // Allowed pairs (truth i, found j, lateral distance).
    s.edges.clear();
    for (i, t) in truth.iter().enumerate() {
        if !(t.x_nm.is_finite() && t.y_nm.is_finite()) {
            continue;
        }
        let (qx, qy) = (t.x_nm + shift[0], t.y_nm + shift[1]);
        grid.near(t.frame, qx, qy, |j| {
            let f = &found[j];
            let d = (f.x_nm - qx).hypot(f.y_nm - qy);
            let axial_ok = params
                .max_axial_nm
                .is_none_or(|m| (f.z_nm - t.z_nm).abs() <= m);
            if d <= gate && axial_ok {
                s.edges.push((0, i, j, d));
            }
        });
    }
    // Connected components of the gating graph (truth node i, found node nt + j).
    s.parent.clear();
    s.parent.extend(0..nt + found.len());
    for &(_, i, j, _) in &s.edges {
        let (a, b) = (find(&mut s.parent, i), find(&mut s.parent, nt + j));
        s.parent[a] = b;
    }
    for k in 0..s.edges.len() {
        s.edges[k].0 = find(&mut s.parent, s.edges[k].1);
    }
    s.edges.sort_unstable_by_key(|e| (e.0, e.1, e.2));
    s.col_of.clear();
    s.col_of.resize(found.len(), usize::MAX);
    let mut start = 0;
    while start < s.edges.len() {
        let root = s.edges[start].0;
        let end = start + s.edges[start..].iter().take_while(|e| e.0 == root).count();
        // Local row/column indices of this component (edges are sorted by truth index within it).
        s.rows.clear();
        s.cols.clear();
        for &(_, i, j, _) in &s.edges[start..end] {
            if s.rows.last() != Some(&i) {
                s.rows.push(i);
            }
            if s.col_of[j] == usize::MAX {
                s.col_of[j] = s.cols.len();
                s.cols.push(j);
            }
        }
        let (r, c) = (s.rows.len(), s.cols.len());
        // A forbidden entry costs more than any full set of allowed pairs, so the optimum has the most pairs.
        let forbidden = 2.0 * gate * (r.min(c) as f64 + 1.0) + 1.0;
        s.cost.clear();
        s.cost.resize(r * c, forbidden);
        let mut row = 0;
        for (k, &(_, i, j, d)) in s.edges[start..end].iter().enumerate() {
            if k > 0 && s.edges[start + k - 1].1 != i {
                row += 1;
            }
            s.cost[row * c + s.col_of[j]] = d;
        }
        s.hungarian.solve(&s.cost, r, c, &mut s.assignment)?;
        for (ri, cj) in s.assignment.iter().enumerate() {
            if let Some(cj) = *cj {
                if s.cost[ri * c + cj] <= gate {
                    let (t, f) = (&truth[s.rows[ri]], &found[s.cols[cj]]);
                    out.push(MatchPair {
                        truth: s.rows[ri],
                        found: s.cols[cj],
                        dx_nm: f.x_nm - t.x_nm,
                        dy_nm: f.y_nm - t.y_nm,
                        dz_nm: f.z_nm - t.z_nm,
                    });
                }
            }
        }
        for &j in &s.cols {
            s.col_of[j] = usize::MAX;
        }
        start = end;
    }
    out.sort_unstable_by_key(|p| p.truth);
    Ok(())
}

/// Mean lateral difference of the pairs, if any.
fn mean_lateral(pairs: &[MatchPair]) -> Option<[f64; 2]> {
    if pairs.is_empty() {
        return None;
    }
    let n = pairs.len() as f64;
    let (sx, sy) = pairs
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p.dx_nm, y + p.dy_nm));
    Some([sx / n, sy / n])
}

/// `100·a/b`, NaN if `b` is 0.
fn percent(a: usize, b: usize) -> f64 {
    if b == 0 {
        f64::NAN
    } else {
        100.0 * a as f64 / b as f64
    }
}

/// Scores `found` against `truth` with the SMLM-Challenge-2016 metrics (see the module docs). Frames are
/// compared as stored (both 0-based).
///
/// # Errors
/// [`ScoreError::InvalidParameter`] for NaN / non-positive gates or negative weights.
pub fn score(
    truth: &[TruthRow],
    found: &[Localization],
    params: &ScoreParams,
) -> Result<ScoreReport, ScoreError> {
    params.validate()?;
    let grid = Grid::new(
        params.max_lateral_nm,
        found
            .iter()
            .enumerate()
            .filter(|(_, f)| f.x_nm.is_finite() && f.y_nm.is_finite())
            .map(|(j, f)| (j, f.frame, f.x_nm, f.y_nm)),
    );
    let mut scratch = MatchScratch::default();
    let mut pairs = Vec::new();
    match_pairs(
        truth,
        found,
        &grid,
        [0.0; 2],
        params,
        &mut scratch,
        &mut pairs,
    )?;
    let mut offset = None;
    if params.remove_lateral_offset {
        let mut shift = [0.0; 2];
        for _ in 0..OFFSET_MAX_ITERATIONS {
            let Some(m) = mean_lateral(&pairs) else { break };
            let moved = (m[0] - shift[0]).hypot(m[1] - shift[1]);
            shift = m;
            if moved < OFFSET_TOLERANCE_NM {
                break;
            }
            match_pairs(truth, found, &grid, shift, params, &mut scratch, &mut pairs)?;
        }
        offset = Some(mean_lateral(&pairs).unwrap_or([f64::NAN; 2]));
    }

    let tp = pairs.len();
    let n = tp as f64;
    let [ox, oy] = offset.filter(|o| o[0].is_finite()).unwrap_or([0.0; 2]);
    let mut sum = [0.0f64; 5]; // Δx, Δy, Δz, lateral², axial²
    for p in &pairs {
        sum[0] += p.dx_nm;
        sum[1] += p.dy_nm;
        sum[2] += p.dz_nm;
        sum[3] += (p.dx_nm - ox).powi(2) + (p.dy_nm - oy).powi(2);
        sum[4] += p.dz_nm * p.dz_nm;
    }
    let mean = |s: f64| if tp == 0 { f64::NAN } else { s / n };
    let jaccard = percent(tp, truth.len() + found.len() - tp);
    let rmse_lateral_nm = mean(sum[3]).sqrt();
    let rmse_axial_nm = mean(sum[4]).sqrt();
    let efficiency = |alpha: f64, rmse: f64| 100.0 - (100.0 - jaccard).hypot(alpha * rmse);
    Ok(ScoreReport {
        jaccard,
        recall: percent(tp, truth.len()),
        precision: percent(tp, found.len()),
        rmse_lateral_nm,
        rmse_axial_nm,
        bias_x_nm: mean(sum[0]),
        bias_y_nm: mean(sum[1]),
        bias_z_nm: mean(sum[2]),
        efficiency_lateral: efficiency(params.alpha_lateral_per_nm, rmse_lateral_nm),
        efficiency_axial: efficiency(params.alpha_axial_per_nm, rmse_axial_nm),
        matched: tp,
        n_truth: truth.len(),
        n_found: found.len(),
        false_negatives: truth.len() - tp,
        false_positives: found.len() - tp,
        lateral_offset_nm: offset,
        params: *params,
        pairs,
    })
}

impl ScoreReport {
    /// A human-readable summary for the CLI.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let p = &self.params;
        let axial_gate = p
            .max_axial_nm
            .map_or_else(|| "none".to_owned(), |a| format!("{a} nm"));
        let _ = writeln!(
            s,
            "matched {} of {} truth and {} found (FN {}, FP {}); gates: lateral {} nm, axial {axial_gate}",
            self.matched,
            self.n_truth,
            self.n_found,
            self.false_negatives,
            self.false_positives,
            p.max_lateral_nm
        );
        let _ = writeln!(
            s,
            "Jaccard {:.2} %   recall {:.2} %   precision {:.2} %",
            self.jaccard, self.recall, self.precision
        );
        let _ = writeln!(
            s,
            "RMSE lateral {:.2} nm   axial {:.2} nm",
            self.rmse_lateral_nm, self.rmse_axial_nm
        );
        let _ = writeln!(
            s,
            "bias x {:.2} nm   y {:.2} nm   z {:.2} nm",
            self.bias_x_nm, self.bias_y_nm, self.bias_z_nm
        );
        let _ = writeln!(
            s,
            "efficiency lateral {:.2} %   axial {:.2} %",
            self.efficiency_lateral, self.efficiency_axial
        );
        if let Some([x, y]) = self.lateral_offset_nm {
            let _ = writeln!(
                s,
                "lateral offset removed before RMSE: x {x:.2} nm, y {y:.2} nm"
            );
        }
        s
    }
}
