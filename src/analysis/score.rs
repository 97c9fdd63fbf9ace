//! Scoring localisations: against simulated ground truth (SMLM Challenge 2016 metrics) and, without truth,
//! from two acquisitions of the same beads (experimental precision, thesis §4.4, Eq. 4.8).
//!
//! # Against ground truth — [`score`]
//! Frame by frame, every truth emitter may be paired with at most one localisation and vice versa. A pair is
//! allowed when the lateral distance is ≤ `max_lateral_nm` (default 250 nm) **and** |Δz| ≤ `max_axial_nm`
//! (default 500 nm; `None` disables the axial gate). Among the allowed pairs the assignment is optimal: it has
//! the largest possible number of pairs and, among those, the smallest total lateral distance. It is solved
//! exactly with the Hungarian algorithm ([`Hungarian`], O(n²m)) on each connected component of the gating
//! graph, so dense frames split into small independent problems.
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
//!
//! # From repeated acquisitions — [`repeat_precision`]
//! Two acquisitions A and B of the same beads are localised; a bead's two localisations are paired when
//! each is the other's nearest neighbour in 3D and they are at most `max_distance_nm` apart (in the same frame
//! by default, so z-stacks recorded twice pair frame by frame). The differences ε = A − B are binned by the
//! pair's mean z (bins of `z_bin_nm`, centred on `z_bin_origin_nm + k·z_bin_nm`) and in each bin, per axis
//! p ∈ {x, y, z},
//!
//! σ_p = √( Σᵢ (ε_p,i − ε̄_p)² / (2(n − 1)) )      (thesis Eq. 4.8)
//!
//! the √2 in the denominator accounting for the difference of two equally precise localisations. Normality of
//! ε is checked with a one-sample Kolmogorov–Smirnov test of the standardised differences
//! (ε − ε̄)/s against N(0, 1), s the sample standard deviation; since mean and spread are estimated from the
//! same data (Lilliefors' setting) the p-values are conservative (too large), as in the thesis' use. The
//! p-value uses the asymptotic Kolmogorov distribution with Stephens' small-sample correction,
//! p = Q((√n + 0.12 + 0.11/√n)·D).
//! One table holding both repeats (frames 2k and 2k+1 are repeats of each other) is handled by
//! [`repeat_precision_alternate_frames`].

use std::collections::HashMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::io::table::{Localization, TruthRow};

/// Errors from scoring.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ScoreError {
    /// A parameter is NaN, infinite, or out of range.
    #[error("parameter {name} = {value} is invalid: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Value given.
        value: f64,
        /// What is required.
        reason: &'static str,
    },
    /// A cost matrix has the wrong size or a non-finite entry.
    #[error("cost matrix: {0}")]
    CostMatrix(String),
    /// An input table is empty.
    #[error("the {0} table is empty")]
    Empty(&'static str),
}

fn positive_finite(name: &'static str, value: f64) -> Result<(), ScoreError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ScoreError::InvalidParameter {
            name,
            value,
            reason: "must be finite and > 0",
        })
    }
}

fn non_negative_finite(name: &'static str, value: f64) -> Result<(), ScoreError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ScoreError::InvalidParameter {
            name,
            value,
            reason: "must be finite and >= 0",
        })
    }
}

// ---------------------------------------------------------------------------------------------------------
// Hungarian algorithm
// ---------------------------------------------------------------------------------------------------------

/// Reusable solver for the rectangular linear assignment problem: minimise Σ cost[r, c(r)] over injective
/// maps between rows and columns (every row assigned if rows ≤ cols, every column otherwise).
///
/// Kuhn–Munkres with row/column potentials and shortest augmenting paths, O(n²·m) for n = min(rows, cols),
/// m = max(rows, cols). Buffers are kept between calls, so repeated solves of similar size allocate nothing.
#[derive(Debug, Default, Clone)]
pub struct Hungarian {
    u: Vec<f64>,
    v: Vec<f64>,
    p: Vec<usize>,
    way: Vec<usize>,
    minv: Vec<f64>,
    used: Vec<bool>,
    transposed: Vec<f64>,
}

impl Hungarian {
    /// An empty solver.
    pub fn new() -> Self {
        Self::default()
    }

    /// Solves the assignment for `cost` (row-major, `rows × cols`, finite entries). On return
    /// `assignment[r]` is the column given to row `r` (`None` only when rows > cols). Returns the minimal
    /// total cost.
    ///
    /// # Errors
    /// [`ScoreError::CostMatrix`] if `cost.len() != rows·cols` or an entry is not finite.
    pub fn solve(
        &mut self,
        cost: &[f64],
        rows: usize,
        cols: usize,
        assignment: &mut Vec<Option<usize>>,
    ) -> Result<f64, ScoreError> {
        if rows.checked_mul(cols) != Some(cost.len()) {
            return Err(ScoreError::CostMatrix(format!(
                "{} entries for a {rows} x {cols} matrix",
                cost.len()
            )));
        }
        if let Some(bad) = cost.iter().position(|c| !c.is_finite()) {
            return Err(ScoreError::CostMatrix(format!(
                "entry {bad} is not finite ({})",
                cost[bad]
            )));
        }
        assignment.clear();
        assignment.resize(rows, None);
        if rows == 0 || cols == 0 {
            return Ok(0.0);
        }
        if rows <= cols {
            self.run(cost, rows, cols)?;
            for j in 1..=cols {
                if self.p[j] != 0 {
                    assignment[self.p[j] - 1] = Some(j - 1);
                }
            }
        } else {
            let mut t = std::mem::take(&mut self.transposed);
            t.clear();
            t.extend((0..cols).flat_map(|c| (0..rows).map(move |r| cost[r * cols + c])));
            let result = self.run(&t, cols, rows);
            self.transposed = t;
            result?;
            // Columns of the transposed problem are our rows.
            for j in 1..=rows {
                if self.p[j] != 0 {
                    assignment[j - 1] = Some(self.p[j] - 1);
                }
            }
        }
        Ok(assignment
            .iter()
            .enumerate()
            .filter_map(|(r, c)| c.map(|c| cost[r * cols + c]))
            .sum())
    }

    /// Core for n ≤ m on the n×m matrix `a`; leaves `p[j]` = 1-based row assigned to 1-based column j.
    fn run(&mut self, a: &[f64], n: usize, m: usize) -> Result<(), ScoreError> {
        fn reset<T: Clone>(v: &mut Vec<T>, len: usize, x: T) {
            v.clear();
            v.resize(len, x);
        }
        reset(&mut self.u, n + 1, 0.0);
        reset(&mut self.v, m + 1, 0.0);
        reset(&mut self.p, m + 1, 0);
        reset(&mut self.way, m + 1, 0);
        reset(&mut self.minv, m + 1, f64::INFINITY);
        reset(&mut self.used, m + 1, false);
        for i in 1..=n {
            self.p[0] = i;
            let mut j0 = 0;
            self.minv.fill(f64::INFINITY);
            self.used.fill(false);
            loop {
                self.used[j0] = true;
                let i0 = self.p[j0];
                let row = &a[(i0 - 1) * m..i0 * m];
                let mut delta = f64::INFINITY;
                let mut j1 = 0;
                for j in 1..=m {
                    if !self.used[j] {
                        let cur = row[j - 1] - self.u[i0] - self.v[j];
                        if cur < self.minv[j] {
                            self.minv[j] = cur;
                            self.way[j] = j0;
                        }
                        if self.minv[j] < delta {
                            delta = self.minv[j];
                            j1 = j;
                        }
                    }
                }
                if j1 == 0 {
                    return Err(ScoreError::CostMatrix(
                        "no augmenting path (costs too large to compare)".into(),
                    ));
                }
                for j in 0..=m {
                    if self.used[j] {
                        self.u[self.p[j]] += delta;
                        self.v[j] -= delta;
                    } else {
                        self.minv[j] -= delta;
                    }
                }
                j0 = j1;
                if self.p[j0] == 0 {
                    break;
                }
            }
            loop {
                let j1 = self.way[j0];
                self.p[j0] = self.p[j1];
                j0 = j1;
                if j0 == 0 {
                    break;
                }
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------------
// Fixed-radius neighbour search
// ---------------------------------------------------------------------------------------------------------

/// Uniform grid of square cells (side `cell` nm) over (frame, x, y), for fixed-radius neighbour queries:
/// every point within `cell` of a query lies in the 3×3 cells around it.
struct Grid {
    cell: f64,
    cells: HashMap<(u32, i64, i64), Vec<usize>>,
}

impl Grid {
    /// Builds the grid from `(index, frame, x, y)`; points must have finite x, y.
    fn new(cell: f64, points: impl Iterator<Item = (usize, u32, f64, f64)>) -> Self {
        let mut g = Self {
            cell,
            cells: HashMap::new(),
        };
        for (i, frame, x, y) in points {
            let k = g.key(x, y);
            g.cells.entry((frame, k.0, k.1)).or_default().push(i);
        }
        g
    }

    fn key(&self, x: f64, y: f64) -> (i64, i64) {
        // `as` saturates, so absurd coordinates cannot overflow.
        (
            (x / self.cell).floor() as i64,
            (y / self.cell).floor() as i64,
        )
    }

    /// Calls `f` for every point in the 3×3 cells around (x, y) in `frame` (a superset of those within
    /// `cell`).
    fn near(&self, frame: u32, x: f64, y: f64, mut f: impl FnMut(usize)) {
        let (cx, cy) = self.key(x, y);
        for dx in -1..=1i64 {
            for dy in -1..=1i64 {
                let (Some(kx), Some(ky)) = (cx.checked_add(dx), cy.checked_add(dy)) else {
                    continue;
                };
                if let Some(v) = self.cells.get(&(frame, kx, ky)) {
                    v.iter().copied().for_each(&mut f);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// Scoring against truth
// ---------------------------------------------------------------------------------------------------------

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

// ---------------------------------------------------------------------------------------------------------
// Ideal scores of a bound-limited estimator
// ---------------------------------------------------------------------------------------------------------

/// Expected scores of an ideal estimator that finds every true emitter and localises it with unbiased
/// Gaussian errors at the Cramér–Rao bound (what "CRLB-efficient and finds all" can reach under the gates).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IdealScores {
    /// Expected Jaccard index (%): `E[TP] / (N + E[FP])` with `E[FP] = N − E[TP]` (a localisation outside
    /// the gates is both a false positive and a miss).
    pub jaccard: f64,
    /// Expected recall = precision (%).
    pub recall: f64,
    /// Emitters whose bound was available (the others count as misses).
    pub n_with_bound: usize,
    /// Number of true emitters.
    pub n_truth: usize,
}

/// Probability that an estimate with independent Gaussian errors `σ = (σx, σy, σz)` (nm) falls inside the
/// lateral gate `r` (disk) and the axial gate `g` (|Δz| ≤ g). The lateral part uses the Rayleigh law with
/// `σ̄² = (σx² + σy²)/2` (exact when σx = σy).
pub fn gate_probability(sigma: [f64; 3], max_lateral_nm: f64, max_axial_nm: Option<f64>) -> f64 {
    let s2 = 0.5 * (sigma[0] * sigma[0] + sigma[1] * sigma[1]);
    let lateral = 1.0 - (-max_lateral_nm * max_lateral_nm / (2.0 * s2)).exp();
    let axial = max_axial_nm.map_or(1.0, |g| {
        libm::erf(g / (sigma[2] * std::f64::consts::SQRT_2))
    });
    lateral * axial
}

/// [`IdealScores`] of `truth` for the bound `bound(photons, background, z_nm) → Some([σx, σy, σz])` (nm) under
/// the gates of `p` (pairing is assumed unambiguous: the emitters are sparse).
///
/// # Errors
/// Invalid gates; an empty truth table.
pub fn ideal_scores(
    truth: &[TruthRow],
    p: &ScoreParams,
    mut bound: impl FnMut(f64, f64, f64) -> Option<[f64; 3]>,
) -> Result<IdealScores, ScoreError> {
    p.validate()?;
    if truth.is_empty() {
        return Err(ScoreError::Empty("truth"));
    }
    let (mut tp, mut n_with) = (0.0, 0usize);
    for t in truth {
        if let Some(s) = bound(t.photons, t.background, t.z_nm) {
            if s.iter().all(|v| v.is_finite() && *v > 0.0) {
                tp += gate_probability(s, p.max_lateral_nm, p.max_axial_nm);
                n_with += 1;
            }
        }
    }
    let n = truth.len() as f64;
    Ok(IdealScores {
        jaccard: 100.0 * tp / (n + (n - tp)),
        recall: 100.0 * tp / n,
        n_with_bound: n_with,
        n_truth: truth.len(),
    })
}

// ---------------------------------------------------------------------------------------------------------
// Kolmogorov–Smirnov test
// ---------------------------------------------------------------------------------------------------------

/// Standard normal CDF Φ(x) = ½(1 + erf(x/√2)).
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * (1.0 + libm::erf(x / std::f64::consts::SQRT_2))
}

/// Survival function of the Kolmogorov distribution, Q(λ) = P(K > λ) = 2 Σₖ (−1)^(k−1) e^(−2k²λ²); for
/// λ < 1.18 the equivalent series 1 − (√(2π)/λ) Σₖ e^(−(2k−1)²π²/(8λ²)) is used (both converge fast there).
/// Q(λ ≤ 0) = 1; NaN gives NaN.
pub fn kolmogorov_sf(lambda: f64) -> f64 {
    if lambda.is_nan() {
        return f64::NAN;
    }
    if lambda <= 0.0 {
        return 1.0;
    }
    let q = if lambda < 1.18 {
        let c = -std::f64::consts::PI.powi(2) / (8.0 * lambda * lambda);
        let sum: f64 = (1..=6)
            .map(|k| (c * f64::from(2 * k - 1).powi(2)).exp())
            .sum();
        1.0 - (2.0 * std::f64::consts::PI).sqrt() / lambda * sum
    } else {
        let sum: f64 = (1..=20)
            .map(|k| {
                let k = f64::from(k);
                let sign = if k % 2.0 == 1.0 { 1.0 } else { -1.0 };
                sign * (-2.0 * k * k * lambda * lambda).exp()
            })
            .sum();
        2.0 * sum
    };
    q.clamp(0.0, 1.0)
}

/// A one-sample Kolmogorov–Smirnov test result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KsTest {
    /// D = sup |F_n − Φ|.
    pub statistic: f64,
    /// Asymptotic p-value with Stephens' correction, Q((√n + 0.12 + 0.11/√n)·D).
    pub p_value: f64,
    /// Sample size.
    pub n: usize,
}

impl KsTest {
    const UNDEFINED: KsTest = KsTest {
        statistic: f64::NAN,
        p_value: f64::NAN,
        n: 0,
    };
}

/// One-sample KS test of `sample` against N(0, 1); sorts `sample` in place. Empty or non-finite samples
/// give NaN statistic and p-value.
pub fn ks_test_normal(sample: &mut [f64]) -> KsTest {
    let n = sample.len();
    if n == 0 || sample.iter().any(|x| !x.is_finite()) {
        return KsTest {
            n,
            ..KsTest::UNDEFINED
        };
    }
    sample.sort_unstable_by(f64::total_cmp);
    let nf = n as f64;
    let d = sample
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let f = normal_cdf(x);
            ((i + 1) as f64 / nf - f).max(f - i as f64 / nf)
        })
        .fold(0.0f64, f64::max);
    let sn = nf.sqrt();
    KsTest {
        statistic: d,
        p_value: kolmogorov_sf((sn + 0.12 + 0.11 / sn) * d),
        n,
    }
}

// ---------------------------------------------------------------------------------------------------------
// Precision from repeated acquisitions
// ---------------------------------------------------------------------------------------------------------

/// Which localisations of A and B may be paired.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum FramePairing {
    /// Only localisations with the same frame number (repeats of a z-stack, frame by frame).
    SameFrame,
    /// Any frame (A and B each one snapshot, or frames not corresponding).
    AnyFrame,
}

/// Parameters of [`repeat_precision`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PrecisionParams {
    /// Largest 3D distance (nm) between the two localisations of one bead. Default 1000.
    pub max_distance_nm: f64,
    /// Width of the z bins (nm). Default 1000.
    pub z_bin_nm: f64,
    /// Centre of one z bin (nm); bins are centred on `z_bin_origin_nm + k·z_bin_nm`. Default 0.
    pub z_bin_origin_nm: f64,
    /// Which localisations may pair. Default [`FramePairing::SameFrame`].
    pub frames: FramePairing,
    /// Bins with fewer pairs are left out of the report (≥ 2). Default 3.
    pub min_pairs_per_bin: usize,
}

impl Default for PrecisionParams {
    fn default() -> Self {
        Self {
            max_distance_nm: 1000.0,
            z_bin_nm: 1000.0,
            z_bin_origin_nm: 0.0,
            frames: FramePairing::SameFrame,
            min_pairs_per_bin: 3,
        }
    }
}

impl PrecisionParams {
    /// Checks the distances are finite and positive and `min_pairs_per_bin ≥ 2`.
    pub fn validate(&self) -> Result<(), ScoreError> {
        positive_finite("max_distance_nm", self.max_distance_nm)?;
        positive_finite("z_bin_nm", self.z_bin_nm)?;
        if !self.z_bin_origin_nm.is_finite() {
            return Err(ScoreError::InvalidParameter {
                name: "z_bin_origin_nm",
                value: self.z_bin_origin_nm,
                reason: "must be finite",
            });
        }
        if self.min_pairs_per_bin < 2 {
            return Err(ScoreError::InvalidParameter {
                name: "min_pairs_per_bin",
                value: self.min_pairs_per_bin as f64,
                reason: "must be at least 2",
            });
        }
        Ok(())
    }
}

/// Precision in one z bin (nm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrecisionBin {
    /// Bin centre (nm).
    pub z_center_nm: f64,
    /// Lower bin edge (nm, inclusive).
    pub z_min_nm: f64,
    /// Upper bin edge (nm, exclusive).
    pub z_max_nm: f64,
    /// Number of pairs in the bin.
    pub n: usize,
    /// σx by Eq. 4.8 (nm).
    pub sigma_x_nm: f64,
    /// σy by Eq. 4.8 (nm).
    pub sigma_y_nm: f64,
    /// σz by Eq. 4.8 (nm).
    pub sigma_z_nm: f64,
    /// Mean x difference A − B (nm): drift between the acquisitions.
    pub mean_diff_x_nm: f64,
    /// Mean y difference A − B (nm).
    pub mean_diff_y_nm: f64,
    /// Mean z difference A − B (nm).
    pub mean_diff_z_nm: f64,
    /// KS normality test of the standardised x differences.
    pub ks_x: KsTest,
    /// KS normality test of the standardised y differences.
    pub ks_y: KsTest,
    /// KS normality test of the standardised z differences.
    pub ks_z: KsTest,
    /// Root-mean-square reported uncertainty in x of the bin's localisations (nm); NaN if not reported.
    pub uncertainty_x_nm: f64,
    /// Root-mean-square reported uncertainty in y (nm).
    pub uncertainty_y_nm: f64,
    /// Root-mean-square reported uncertainty in z (nm).
    pub uncertainty_z_nm: f64,
    /// Standard deviation of the x difference divided by its reported uncertainty `√(u_A² + u_B²)`
    /// (1 = calibrated uncertainties); NaN if uncertainties are missing.
    pub error_ratio_x: f64,
    /// The same for y.
    pub error_ratio_y: f64,
    /// The same for z.
    pub error_ratio_z: f64,
}

/// Indices of the two localisations of one bead (into A and B, or both into the single table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RepeatPair {
    /// Index of the localisation in A.
    pub a: usize,
    /// Index of the localisation in B.
    pub b: usize,
}

/// Result of [`repeat_precision`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrecisionReport {
    /// Bins with at least `min_pairs_per_bin` pairs, by increasing z.
    pub bins: Vec<PrecisionBin>,
    /// Localisations in A.
    pub n_a: usize,
    /// Localisations in B.
    pub n_b: usize,
    /// Mutual-nearest-neighbour pairs found (including those in bins left out).
    pub n_pairs: usize,
    /// Unweighted mean of the bins' σx (nm); NaN without bins.
    pub mean_sigma_x_nm: f64,
    /// Unweighted mean of the bins' σy (nm).
    pub mean_sigma_y_nm: f64,
    /// Unweighted mean of the bins' σz (nm).
    pub mean_sigma_z_nm: f64,
    /// Over all binned pairs: standard deviation of (x_A − x_B) / √(u_A² + u_B²) with the reported
    /// uncertainties u (1 = calibrated); NaN if uncertainties are missing.
    pub error_ratio_x: f64,
    /// The same for y.
    pub error_ratio_y: f64,
    /// The same for z.
    pub error_ratio_z: f64,
    /// The parameters used.
    pub params: PrecisionParams,
    /// All pairs, sorted by A index (not serialised).
    #[serde(skip_serializing)]
    pub pairs: Vec<RepeatPair>,
}

/// A localisation reduced to what pairing needs.
#[derive(Clone, Copy)]
struct Point {
    index: usize,
    frame: u32,
    p: [f64; 3],
    /// Reported uncertainties (nm; NaN if absent).
    u: [f64; 3],
}

fn points<'a>(
    locs: impl Iterator<Item = (usize, &'a Localization)>,
    frame: impl Fn(u32) -> u32,
) -> Vec<Point> {
    locs.filter(|(_, l)| l.x_nm.is_finite() && l.y_nm.is_finite() && l.z_nm.is_finite())
        .map(|(index, l)| Point {
            index,
            frame: frame(l.frame),
            p: [l.x_nm, l.y_nm, l.z_nm],
            u: [l.uncertainty_x_nm, l.uncertainty_y_nm, l.uncertainty_z_nm],
        })
        .collect()
}

/// For each point of `from`, the nearest point of `to` within `r` (3D), by index into `to`.
fn nearest_within(from: &[Point], to: &[Point], r: f64, same_frame: bool) -> Vec<Option<usize>> {
    let key = |p: &Point| if same_frame { p.frame } else { 0 };
    let grid = Grid::new(
        r,
        to.iter()
            .enumerate()
            .map(|(k, p)| (k, key(p), p.p[0], p.p[1])),
    );
    from.iter()
        .map(|q| {
            let mut best = None;
            let mut best_d2 = r * r;
            grid.near(key(q), q.p[0], q.p[1], |k| {
                let d2: f64 = (0..3).map(|a| (to[k].p[a] - q.p[a]).powi(2)).sum();
                if d2 < best_d2 || (d2 == best_d2 && best.is_none()) {
                    best_d2 = d2;
                    best = Some(k);
                }
            });
            best
        })
        .collect()
}

/// σ (Eq. 4.8), mean and KS test of one axis of a bin's differences; `buf` is scratch.
fn axis_stats(eps: impl Iterator<Item = f64> + Clone, buf: &mut Vec<f64>) -> (f64, f64, KsTest) {
    buf.clear();
    buf.extend(eps);
    let n = buf.len() as f64;
    let mean = buf.iter().sum::<f64>() / n;
    let ss: f64 = buf.iter().map(|e| (e - mean).powi(2)).sum();
    let sigma = (ss / (2.0 * (n - 1.0))).sqrt();
    let s = (ss / (n - 1.0)).sqrt();
    let ks = if s > 0.0 && s.is_finite() {
        for e in buf.iter_mut() {
            *e = (*e - mean) / s;
        }
        ks_test_normal(buf)
    } else {
        KsTest {
            n: buf.len(),
            ..KsTest::UNDEFINED
        }
    };
    (sigma, mean, ks)
}

/// Standard deviation of `(A − B) / √(u_A² + u_B²)` on one axis, after removing the mean difference; NaN if
/// fewer than 2 pairs or any uncertainty is missing or not positive.
fn error_ratio_std<'a>(pairs: impl Iterator<Item = (&'a Point, &'a Point)>, axis: usize) -> f64 {
    let mut v = Vec::new();
    for (pa, pb) in pairs {
        let s2 = pa.u[axis].powi(2) + pb.u[axis].powi(2);
        if !(s2.is_finite() && s2 > 0.0) {
            return f64::NAN;
        }
        v.push((pa.p[axis] - pb.p[axis]) / s2.sqrt());
    }
    if v.len() < 2 {
        return f64::NAN;
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (v.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

fn precision_core(
    a: &[Point],
    b: &[Point],
    n_a: usize,
    n_b: usize,
    params: &PrecisionParams,
) -> PrecisionReport {
    let same_frame = params.frames == FramePairing::SameFrame;
    let r = params.max_distance_nm;
    let nn_a = nearest_within(a, b, r, same_frame);
    let nn_b = nearest_within(b, a, r, same_frame);
    // Mutual pairs: (bin, A point, B point).
    let w = params.z_bin_nm;
    let mut pairs: Vec<(i64, usize, usize)> = nn_a
        .iter()
        .enumerate()
        .filter_map(|(i, nb)| {
            let j = (*nb)?;
            (nn_b[j] == Some(i)).then(|| {
                let z = 0.5 * (a[i].p[2] + b[j].p[2]);
                (((z - params.z_bin_origin_nm) / w).round() as i64, i, j)
            })
        })
        .collect();
    pairs.sort_unstable();

    let mut bins = Vec::new();
    let mut buf = Vec::new();
    for group in pairs.chunk_by(|p, q| p.0 == q.0) {
        if group.len() < params.min_pairs_per_bin {
            continue;
        }
        let eps = |axis: usize| {
            group
                .iter()
                .map(move |&(_, i, j)| a[i].p[axis] - b[j].p[axis])
        };
        let (sigma_x_nm, mean_diff_x_nm, ks_x) = axis_stats(eps(0), &mut buf);
        let (sigma_y_nm, mean_diff_y_nm, ks_y) = axis_stats(eps(1), &mut buf);
        let (sigma_z_nm, mean_diff_z_nm, ks_z) = axis_stats(eps(2), &mut buf);
        let rms_u = |axis: usize| {
            let ss: f64 = group
                .iter()
                .map(|&(_, i, j)| a[i].u[axis].powi(2) + b[j].u[axis].powi(2))
                .sum();
            (ss / (2 * group.len()) as f64).sqrt()
        };
        let ratio =
            |axis: usize| error_ratio_std(group.iter().map(|&(_, i, j)| (&a[i], &b[j])), axis);
        let z_center_nm = params.z_bin_origin_nm + group[0].0 as f64 * w;
        bins.push(PrecisionBin {
            z_center_nm,
            z_min_nm: z_center_nm - 0.5 * w,
            z_max_nm: z_center_nm + 0.5 * w,
            n: group.len(),
            sigma_x_nm,
            sigma_y_nm,
            sigma_z_nm,
            mean_diff_x_nm,
            mean_diff_y_nm,
            mean_diff_z_nm,
            ks_x,
            ks_y,
            ks_z,
            uncertainty_x_nm: rms_u(0),
            uncertainty_y_nm: rms_u(1),
            uncertainty_z_nm: rms_u(2),
            error_ratio_x: ratio(0),
            error_ratio_y: ratio(1),
            error_ratio_z: ratio(2),
        });
    }
    let mean_over_bins = |f: fn(&PrecisionBin) -> f64| {
        if bins.is_empty() {
            f64::NAN
        } else {
            bins.iter().map(f).sum::<f64>() / bins.len() as f64
        }
    };
    let mut out_pairs: Vec<RepeatPair> = pairs
        .iter()
        .map(|&(_, i, j)| RepeatPair {
            a: a[i].index,
            b: b[j].index,
        })
        .collect();
    out_pairs.sort_unstable_by_key(|p| p.a);
    // Pairs in reported bins only.
    let binned: Vec<(&Point, &Point)> = pairs
        .chunk_by(|p, q| p.0 == q.0)
        .filter(|g| g.len() >= params.min_pairs_per_bin)
        .flatten()
        .map(|&(_, i, j)| (&a[i], &b[j]))
        .collect();
    PrecisionReport {
        error_ratio_x: error_ratio_std(binned.iter().copied(), 0),
        error_ratio_y: error_ratio_std(binned.iter().copied(), 1),
        error_ratio_z: error_ratio_std(binned.iter().copied(), 2),
        mean_sigma_x_nm: mean_over_bins(|b| b.sigma_x_nm),
        mean_sigma_y_nm: mean_over_bins(|b| b.sigma_y_nm),
        mean_sigma_z_nm: mean_over_bins(|b| b.sigma_z_nm),
        bins,
        n_a,
        n_b,
        n_pairs: pairs.len(),
        params: *params,
        pairs: out_pairs,
    }
}

/// Experimental precision from two acquisitions `a` and `b` of the same beads (see the module docs).
/// Localisations with non-finite x, y or z are ignored.
///
/// # Errors
/// [`ScoreError::InvalidParameter`] for invalid `params`.
pub fn repeat_precision(
    a: &[Localization],
    b: &[Localization],
    params: &PrecisionParams,
) -> Result<PrecisionReport, ScoreError> {
    params.validate()?;
    let pa = points(a.iter().enumerate(), |f| f);
    let pb = points(b.iter().enumerate(), |f| f);
    Ok(precision_core(&pa, &pb, a.len(), b.len(), params))
}

/// Experimental precision from one table holding both acquisitions interleaved: frames 2k (A) and 2k+1 (B)
/// are repeats of each other. Pairs are only formed within such a frame pair (`params.frames` is ignored);
/// pair indices refer to `locs`, and `n_a` / `n_b` count the even / odd frames.
///
/// # Errors
/// [`ScoreError::InvalidParameter`] for invalid `params`.
pub fn repeat_precision_alternate_frames(
    locs: &[Localization],
    params: &PrecisionParams,
) -> Result<PrecisionReport, ScoreError> {
    params.validate()?;
    let params = PrecisionParams {
        frames: FramePairing::SameFrame,
        ..*params
    };
    let even = |l: &&Localization| l.frame.is_multiple_of(2);
    let pa = points(locs.iter().enumerate().filter(|(_, l)| even(l)), |f| f / 2);
    let pb = points(locs.iter().enumerate().filter(|(_, l)| !even(l)), |f| f / 2);
    let n_a = locs.iter().filter(even).count();
    Ok(precision_core(&pa, &pb, n_a, locs.len() - n_a, &params))
}

impl PrecisionReport {
    /// A human-readable table for the CLI.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "repeat precision: {} pairs from {} (A) and {} (B) localisations; max distance {} nm, z bins {} nm",
            self.n_pairs, self.n_a, self.n_b, self.params.max_distance_nm, self.params.z_bin_nm
        );
        let _ = writeln!(
            s,
            "{:>10} {:>7} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>7} {:>7} {:>7}",
            "z [nm]",
            "n",
            "sx [nm]",
            "sy [nm]",
            "sz [nm]",
            "KS p x",
            "KS p y",
            "KS p z",
            "err/u x",
            "err/u y",
            "err/u z"
        );
        for b in &self.bins {
            let _ = writeln!(
                s,
                "{:>10.0} {:>7} {:>9.2} {:>9.2} {:>9.2} {:>8.3} {:>8.3} {:>8.3} {:>7.2} {:>7.2} {:>7.2}",
                b.z_center_nm,
                b.n,
                b.sigma_x_nm,
                b.sigma_y_nm,
                b.sigma_z_nm,
                b.ks_x.p_value,
                b.ks_y.p_value,
                b.ks_z.p_value,
                b.error_ratio_x,
                b.error_ratio_y,
                b.error_ratio_z
            );
        }
        let _ = writeln!(
            s,
            "mean over {} bins: sx {:.2} nm, sy {:.2} nm, sz {:.2} nm",
            self.bins.len(),
            self.mean_sigma_x_nm,
            self.mean_sigma_y_nm,
            self.mean_sigma_z_nm
        );
        let _ = writeln!(
            s,
            "uncertainty calibration (std of difference / reported uncertainty, 1 = calibrated): \
             x {:.2}, y {:.2}, z {:.2}",
            self.error_ratio_x, self.error_ratio_y, self.error_ratio_z
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn truth_at(frame: u32, x: f64, y: f64, z: f64) -> TruthRow {
        TruthRow {
            frame,
            x_nm: x,
            y_nm: y,
            z_nm: z,
            photons: 1000.0,
            background: 10.0,
        }
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// 100 truth points in 10 frames on a 2 µm grid.
    fn grid_truth() -> Vec<TruthRow> {
        (0..100u32)
            .map(|i| {
                let k = f64::from(i % 10);
                truth_at(
                    i / 10,
                    1000.0 + 2000.0 * k,
                    500.0 + 2000.0 * k,
                    -300.0 + 50.0 * k,
                )
            })
            .collect()
    }

    #[test]
    fn score_with_known_perturbations() {
        let truth = grid_truth();
        // Every truth with i % 10 == 3 is missed; matched ones are offset by (5 ± 3, −3 ± 4, 20 ± 10), the
        // sign alternating over the matched ones; 7 spurious ones lie ≥ 1 µm from any truth.
        let mut found = Vec::new();
        let mut sign = 1.0;
        for (i, t) in truth.iter().enumerate() {
            if i % 10 == 3 {
                continue;
            }
            found.push(Localization::new(
                t.frame,
                t.x_nm + 5.0 + 3.0 * sign,
                t.y_nm - 3.0 + 4.0 * sign,
                t.z_nm + 20.0 + 10.0 * sign,
            ));
            sign = -sign;
        }
        for k in 0..7u32 {
            found.push(Localization::new(
                k,
                2000.0 + 2000.0 * f64::from(k),
                500.0,
                0.0,
            ));
        }
        let r = score(&truth, &found, &ScoreParams::default()).unwrap();
        assert_eq!((r.matched, r.n_truth, r.n_found), (90, 100, 97));
        assert_eq!((r.false_negatives, r.false_positives), (10, 7));
        let j = 100.0 * 90.0 / 107.0;
        assert!(close(r.jaccard, j, 1e-12), "{}", r.jaccard);
        assert!(close(r.recall, 90.0, 1e-12));
        assert!(close(r.precision, 100.0 * 90.0 / 97.0, 1e-12));
        // mean((5 ± 3)² + (−3 ± 4)²) = 34 + 25 = 59; mean((20 ± 10)²) = 500.
        assert!(
            close(r.rmse_lateral_nm, 59f64.sqrt(), 1e-9),
            "{}",
            r.rmse_lateral_nm
        );
        assert!(
            close(r.rmse_axial_nm, 500f64.sqrt(), 1e-9),
            "{}",
            r.rmse_axial_nm
        );
        assert!(
            close(r.bias_x_nm, 5.0, 1e-9)
                && close(r.bias_y_nm, -3.0, 1e-9)
                && close(r.bias_z_nm, 20.0, 1e-9)
        );
        let e_lat = 100.0 - ((100.0 - j).powi(2) + 59.0).sqrt();
        let e_ax = 100.0 - ((100.0 - j).powi(2) + 0.25 * 500.0).sqrt();
        assert!(close(r.efficiency_lateral, e_lat, 1e-9) && close(r.efficiency_axial, e_ax, 1e-9));
        // Pairs point at the right rows.
        for p in &r.pairs {
            assert!(p.truth % 10 != 3);
            assert_eq!(found[p.found].frame, truth[p.truth].frame);
            assert!((found[p.found].x_nm - truth[p.truth].x_nm - p.dx_nm).abs() < 1e-12);
        }
        assert_eq!(r.lateral_offset_nm, None);
        let text = r.to_text();
        assert!(text.contains("Jaccard 84.11 %"), "{text}");
        let v = serde_json::to_value(&r).unwrap();
        for key in [
            "jaccard",
            "recall",
            "precision",
            "rmse_lateral_nm",
            "rmse_axial_nm",
            "bias_x_nm",
            "bias_y_nm",
            "bias_z_nm",
            "efficiency_lateral",
            "efficiency_axial",
            "matched",
            "n_truth",
            "n_found",
        ] {
            assert!(v.get(key).is_some(), "missing {key}");
        }
        assert!(v.get("pairs").is_none());
    }

    #[test]
    fn constant_lateral_offset_is_removed() {
        let truth = grid_truth();
        let mut sign = 1.0;
        let found: Vec<Localization> = truth
            .iter()
            .map(|t| {
                sign = -sign;
                Localization::new(
                    t.frame,
                    t.x_nm + 120.0 + 3.0 * sign,
                    t.y_nm - 80.0 + 4.0 * sign,
                    t.z_nm,
                )
            })
            .collect();
        let raw = score(&truth, &found, &ScoreParams::default()).unwrap();
        assert!(close(
            raw.rmse_lateral_nm,
            (120f64.powi(2) + 80f64.powi(2) + 25.0).sqrt(),
            1e-9
        ));
        let params = ScoreParams {
            remove_lateral_offset: true,
            ..ScoreParams::default()
        };
        let r = score(&truth, &found, &params).unwrap();
        assert_eq!(r.matched, 100);
        let [ox, oy] = r.lateral_offset_nm.unwrap();
        assert!(
            close(ox, 120.0, 1e-9) && close(oy, -80.0, 1e-9),
            "{ox} {oy}"
        );
        assert!(close(r.rmse_lateral_nm, 5.0, 1e-9), "{}", r.rmse_lateral_nm);
        assert!(close(r.bias_x_nm, 120.0, 1e-9));
    }

    #[test]
    fn offset_removal_recovers_matches_lost_at_the_gate() {
        // Offset 230 nm with ±30 nm scatter: half the raw pairs are beyond 250 nm; after removing the offset
        // estimated from the other half, all match.
        let truth = grid_truth();
        let mut sign = 1.0;
        let found: Vec<Localization> = truth
            .iter()
            .map(|t| {
                sign = -sign;
                Localization::new(t.frame, t.x_nm + 230.0 + 30.0 * sign, t.y_nm, t.z_nm)
            })
            .collect();
        let raw = score(&truth, &found, &ScoreParams::default()).unwrap();
        assert_eq!(raw.matched, 50);
        let params = ScoreParams {
            remove_lateral_offset: true,
            ..ScoreParams::default()
        };
        let r = score(&truth, &found, &params).unwrap();
        assert_eq!(r.matched, 100);
        assert!(close(r.lateral_offset_nm.unwrap()[0], 230.0, 1e-9));
        assert!(close(r.rmse_lateral_nm, 30.0, 1e-9));
    }

    #[test]
    fn gating_respects_lateral_axial_and_frame() {
        let truth: Vec<TruthRow> = (0..6).map(|f| truth_at(f, 0.0, 0.0, 0.0)).collect();
        let found = vec![
            Localization::new(0, 249.9, 0.0, 0.0),   // lateral inside
            Localization::new(1, 0.0, -250.1, 0.0),  // lateral outside
            Localization::new(2, 150.0, 199.0, 0.0), // hypot = 249.0: inside
            Localization::new(3, 0.0, 0.0, 499.0),   // axial inside
            Localization::new(4, 0.0, 0.0, -501.0),  // axial outside
            Localization::new(6, 0.0, 0.0, 0.0),     // wrong frame
        ];
        let r = score(&truth, &found, &ScoreParams::default()).unwrap();
        let matched: Vec<usize> = r.pairs.iter().map(|p| p.found).collect();
        assert_eq!(matched, vec![0, 2, 3]);
        let no_axial = ScoreParams {
            max_axial_nm: None,
            ..ScoreParams::default()
        };
        let r = score(&truth, &found, &no_axial).unwrap();
        let matched: Vec<usize> = r.pairs.iter().map(|p| p.found).collect();
        assert_eq!(matched, vec![0, 2, 3, 4]);
        for bad in [f64::NAN, 0.0, -1.0, f64::INFINITY] {
            let p = ScoreParams {
                max_lateral_nm: bad,
                ..ScoreParams::default()
            };
            assert!(matches!(
                score(&truth, &found, &p),
                Err(ScoreError::InvalidParameter { .. })
            ));
        }
        // Empty inputs: defined counts, undefined ratios.
        let r = score(&[], &[], &ScoreParams::default()).unwrap();
        assert!(r.jaccard.is_nan() && r.rmse_lateral_nm.is_nan() && r.matched == 0);
    }

    #[test]
    fn assignment_maximises_matches_before_minimising_distance() {
        // Truth A at 0, B at 240; found P at 120, Q at −120. Greedy nearest gives A–P (or A–Q) and may leave
        // B alone; the optimum pairs B–P and A–Q.
        let truth = vec![truth_at(0, 0.0, 0.0, 0.0), truth_at(0, 240.0, 0.0, 0.0)];
        let found = vec![
            Localization::new(0, 120.0, 0.0, 0.0),
            Localization::new(0, -120.0, 0.0, 0.0),
        ];
        let r = score(&truth, &found, &ScoreParams::default()).unwrap();
        assert_eq!(r.matched, 2);
        let pairs: Vec<(usize, usize)> = r.pairs.iter().map(|p| (p.truth, p.found)).collect();
        assert_eq!(pairs, vec![(0, 1), (1, 0)]);
        // Among equal cardinalities the total distance is minimal: A at 0, B at 100; P at 10, Q at 90.
        let truth = vec![truth_at(0, 0.0, 0.0, 0.0), truth_at(0, 100.0, 0.0, 0.0)];
        let found = vec![
            Localization::new(0, 90.0, 0.0, 0.0),
            Localization::new(0, 10.0, 0.0, 0.0),
        ];
        let r = score(&truth, &found, &ScoreParams::default()).unwrap();
        let pairs: Vec<(usize, usize)> = r.pairs.iter().map(|p| (p.truth, p.found)).collect();
        assert_eq!(pairs, vec![(0, 1), (1, 0)]);
        assert!(close(r.rmse_lateral_nm, 10.0, 1e-12));
    }

    /// Minimum total cost over all injective assignments, by exhaustive search.
    fn brute_force(cost: &[f64], rows: usize, cols: usize) -> f64 {
        fn rec(cost: &[f64], rows: usize, cols: usize, r: usize, used: &mut Vec<bool>) -> f64 {
            if r == rows {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            // When rows > cols some rows stay unassigned; allow skipping if enough rows remain.
            let free_cols = used.iter().filter(|u| !**u).count();
            if rows - r > free_cols {
                best = best.min(rec(cost, rows, cols, r + 1, used));
            }
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    best = best.min(cost[r * cols + c] + rec(cost, rows, cols, r + 1, used));
                    used[c] = false;
                }
            }
            best
        }
        rec(cost, rows, cols, 0, &mut vec![false; cols])
    }

    #[test]
    fn hungarian_agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut h = Hungarian::new();
        let mut assignment = Vec::new();
        for case in 0..300 {
            let rows = rng.gen_range(1..=6);
            let cols = rng.gen_range(1..=6);
            // Integer-valued costs make ties common, which exercises the degenerate paths.
            let cost: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    if case % 2 == 0 {
                        rng.gen_range(0..10) as f64
                    } else {
                        rng.gen::<f64>() * 100.0
                    }
                })
                .collect();
            let total = h.solve(&cost, rows, cols, &mut assignment).unwrap();
            let expected = brute_force(&cost, rows, cols);
            assert!(
                close(total, expected, 1e-9),
                "case {case}: {total} vs {expected}"
            );
            // The assignment is injective, of full size, and has the reported cost.
            let mut seen = vec![false; cols];
            let mut sum = 0.0;
            for (r, c) in assignment.iter().enumerate() {
                if let Some(c) = *c {
                    assert!(!seen[c]);
                    seen[c] = true;
                    sum += cost[r * cols + c];
                }
            }
            assert_eq!(assignment.iter().flatten().count(), rows.min(cols));
            assert!(close(sum, total, 1e-9));
        }
        assert!(h.solve(&[1.0, 2.0], 2, 2, &mut assignment).is_err());
        assert!(h.solve(&[1.0, f64::NAN], 1, 2, &mut assignment).is_err());
    }

    #[test]
    fn kolmogorov_distribution_and_ks_statistic() {
        // Q(λ) from the alternating series, to 1e-10, on both branches.
        for (l, q) in [
            (0.5, 0.963_945_243_664_875_1),
            (1.0, 0.269_999_671_677_354_56),
            (1.36, 0.049_485_876_755_377_876),
            (2.0, 0.000_670_925_255_779_695_3),
        ] {
            assert!(
                close(kolmogorov_sf(l), q, 1e-10),
                "Q({l}) = {}",
                kolmogorov_sf(l)
            );
        }
        assert_eq!(kolmogorov_sf(0.0), 1.0);
        // By hand: Φ(−1) = 0.158655, Φ(0) = 0.5, Φ(0.5) = 0.691462; n = 3;
        // D = max(1/3 − 0.1587, 0.1587, 2/3 − 0.5, 0.5 − 1/3, 1 − 0.6915, 0.6915 − 2/3) = 0.308538.
        let mut x = [0.5, -1.0, 0.0];
        let ks = ks_test_normal(&mut x);
        assert!(
            close(ks.statistic, 0.308_537_538_725_986_9, 1e-12),
            "{}",
            ks.statistic
        );
        // p = Q((√3 + 0.12 + 0.11/√3)·D).
        assert!(
            close(ks.p_value, 0.875_942_677_655_748_1, 1e-9),
            "{}",
            ks.p_value
        );
        assert_eq!(ks.n, 3);
        assert!(ks_test_normal(&mut []).statistic.is_nan());
        assert!(ks_test_normal(&mut [f64::NAN]).p_value.is_nan());
    }

    /// `n` beads spread over 2 mm × 2 mm in one frame, at z = k·1 µm ± 0.4 µm, k ∈ {−2, …, 2} (so the
    /// default bins each hold one layer, away from the bin edges).
    fn beads(n: usize, rng: &mut ChaCha8Rng) -> Vec<Localization> {
        (0..n)
            .map(|_| {
                Localization::new(
                    0,
                    rng.gen::<f64>() * 2e6,
                    rng.gen::<f64>() * 2e6,
                    1000.0 * f64::from(rng.gen_range(-2..=2)) + rng.gen_range(-400.0..400.0),
                )
            })
            .collect()
    }

    fn jitter(locs: &[Localization], sigma: [f64; 3], rng: &mut ChaCha8Rng) -> Vec<Localization> {
        let d: Vec<Normal<f64>> = sigma
            .iter()
            .map(|s| Normal::new(0.0, *s).unwrap())
            .collect();
        locs.iter()
            .map(|l| {
                let mut l = l.clone();
                l.x_nm += d[0].sample(rng);
                l.y_nm += d[1].sample(rng);
                l.z_nm += d[2].sample(rng);
                l
            })
            .collect()
    }

    #[test]
    fn repeat_precision_closed_form() {
        // Three beads, differences x = 1, 3, 5 nm: σ = √(((1−3)² + 0 + (5−3)²)/(2·2)) = √2.
        let b: Vec<Localization> = (0..3)
            .map(|i| Localization::new(0, 1e4 * f64::from(i), 0.0, 100.0))
            .collect();
        let mut a = b.clone();
        for (l, e) in a.iter_mut().zip([1.0, 3.0, 5.0]) {
            l.x_nm += e;
            l.z_nm += 2.0 * e;
        }
        let r = repeat_precision(&a, &b, &PrecisionParams::default()).unwrap();
        assert_eq!(r.bins.len(), 1);
        let bin = &r.bins[0];
        assert_eq!((bin.n, bin.z_center_nm), (3, 0.0));
        assert!(
            close(bin.sigma_x_nm, 2f64.sqrt(), 1e-12) && close(bin.sigma_z_nm, 8f64.sqrt(), 1e-12)
        );
        assert!(close(bin.sigma_y_nm, 0.0, 1e-12) && close(bin.mean_diff_x_nm, 3.0, 1e-12));
        assert!(bin.ks_y.p_value.is_nan());
        assert_eq!(
            r.pairs,
            vec![
                RepeatPair { a: 0, b: 0 },
                RepeatPair { a: 1, b: 1 },
                RepeatPair { a: 2, b: 2 }
            ]
        );
    }

    #[test]
    fn repeat_precision_recovers_sigma_and_passes_ks_for_gaussian_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let truth = beads(20_000, &mut rng);
        let sigma = [10.0, 15.0, 50.0];
        let mut a = jitter(&truth, sigma, &mut rng);
        let mut b = jitter(&truth, sigma, &mut rng);
        // Reported uncertainties: 2× too large in x, right in y, 2× too small in z.
        for l in a.iter_mut().chain(b.iter_mut()) {
            l.uncertainty_x_nm = 2.0 * sigma[0];
            l.uncertainty_y_nm = sigma[1];
            l.uncertainty_z_nm = 0.5 * sigma[2];
        }
        let r = repeat_precision(&a, &b, &PrecisionParams::default()).unwrap();
        assert!(r.n_pairs >= 19_990, "{}", r.n_pairs);
        for (got, want) in [
            (r.error_ratio_x, 0.5),
            (r.error_ratio_y, 1.0),
            (r.error_ratio_z, 2.0),
        ] {
            assert!(
                (got / want - 1.0).abs() < 0.03,
                "error ratio {got} vs {want}"
            );
        }
        let b0 = &r.bins[0];
        assert!((b0.uncertainty_x_nm / 20.0 - 1.0).abs() < 1e-12);
        assert!(
            (b0.error_ratio_z / 2.0 - 1.0).abs() < 0.06,
            "{}",
            b0.error_ratio_z
        );
        let centres: Vec<f64> = r.bins.iter().map(|b| b.z_center_nm).collect();
        assert_eq!(centres, vec![-2000.0, -1000.0, 0.0, 1000.0, 2000.0]);
        for bin in &r.bins {
            assert!(bin.n > 3500, "{}", bin.n);
            for (got, want) in [
                (bin.sigma_x_nm, sigma[0]),
                (bin.sigma_y_nm, sigma[1]),
                (bin.sigma_z_nm, sigma[2]),
            ] {
                assert!(
                    (got / want - 1.0).abs() < 0.05,
                    "bin {}: {got} vs {want}",
                    bin.z_center_nm
                );
            }
            for ks in [bin.ks_x, bin.ks_y, bin.ks_z] {
                assert!(ks.p_value > 0.01, "bin {}: {ks:?}", bin.z_center_nm);
            }
        }
        for (got, want) in [
            (r.mean_sigma_x_nm, 10.0),
            (r.mean_sigma_y_nm, 15.0),
            (r.mean_sigma_z_nm, 50.0),
        ] {
            assert!((got / want - 1.0).abs() < 0.02, "{got} vs {want}");
        }
        let text = r.to_text();
        eprintln!("{text}");
        assert!(text.contains("mean over 5 bins"));
    }

    #[test]
    fn ks_rejects_bimodal_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let b = beads(2000, &mut rng);
        // x differences ±3σ + U(−σ/2, σ/2) (bimodal, σ = 10 nm); y and z differences Gaussian.
        let noise = Normal::new(0.0, 10.0).unwrap();
        let a: Vec<Localization> = b
            .iter()
            .map(|l| {
                let mut l = l.clone();
                let side = if rng.gen::<bool>() { 30.0 } else { -30.0 };
                l.x_nm += side + rng.gen_range(-5.0..5.0);
                l.y_nm += noise.sample(&mut rng);
                l.z_nm += noise.sample(&mut rng);
                l
            })
            .collect();
        let params = PrecisionParams {
            z_bin_nm: 10_000.0,
            ..PrecisionParams::default()
        };
        let r = repeat_precision(&a, &b, &params).unwrap();
        assert_eq!(r.bins.len(), 1);
        let bin = &r.bins[0];
        assert_eq!(bin.n, 2000);
        eprintln!("bimodal x: {:?}; gaussian y: {:?}", bin.ks_x, bin.ks_y);
        assert!(bin.ks_x.p_value < 1e-6, "{:?}", bin.ks_x);
        assert!(
            bin.ks_y.p_value > 0.01 && bin.ks_z.p_value > 0.01,
            "{:?} {:?}",
            bin.ks_y,
            bin.ks_z
        );
    }

    #[test]
    fn pairing_is_mutual_and_alternate_frames_match_two_tables() {
        // Two A points near one B point: only the nearer pairs.
        let b = vec![Localization::new(0, 0.0, 0.0, 0.0)];
        let a = vec![
            Localization::new(0, 300.0, 0.0, 0.0),
            Localization::new(0, 0.0, 100.0, 0.0),
        ];
        let r = repeat_precision(&a, &b, &PrecisionParams::default()).unwrap();
        assert_eq!(r.pairs, vec![RepeatPair { a: 1, b: 0 }]);
        // Different frames do not pair unless asked.
        let c = vec![Localization::new(1, 0.0, 0.0, 0.0)];
        assert_eq!(
            repeat_precision(&a, &c, &PrecisionParams::default())
                .unwrap()
                .n_pairs,
            0
        );
        let any = PrecisionParams {
            frames: FramePairing::AnyFrame,
            ..PrecisionParams::default()
        };
        assert_eq!(repeat_precision(&a, &c, &any).unwrap().n_pairs, 1);

        // A z-stack of 4 depths recorded twice, interleaved as frames 2k, 2k+1.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let base = beads(300, &mut rng);
        let (mut ta, mut tb, mut one) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..4u32 {
            let layer: Vec<Localization> = base
                .iter()
                .map(|l| Localization::new(k, l.x_nm, l.y_nm, f64::from(k) * 1000.0))
                .collect();
            let la = jitter(&layer, [10.0, 10.0, 40.0], &mut rng);
            let lb = jitter(&layer, [10.0, 10.0, 40.0], &mut rng);
            for (p, q) in la.iter().zip(&lb) {
                one.push(Localization {
                    frame: 2 * k,
                    ..p.clone()
                });
                one.push(Localization {
                    frame: 2 * k + 1,
                    ..q.clone()
                });
            }
            ta.extend(la);
            tb.extend(lb);
        }
        let two = repeat_precision(&ta, &tb, &PrecisionParams::default()).unwrap();
        let alt = repeat_precision_alternate_frames(&one, &PrecisionParams::default()).unwrap();
        assert_eq!(two.n_pairs, 1200);
        assert_eq!(alt.n_pairs, 1200);
        assert_eq!((alt.n_a, alt.n_b), (1200, 1200));
        // NaN uncertainties (none reported) compare unequal; compare the serialised bins (NaN → null).
        assert_eq!(
            serde_json::to_string(&two.bins).unwrap(),
            serde_json::to_string(&alt.bins).unwrap()
        );
        // Pair indices refer to the interleaved table: A even rows, B the following odd row.
        assert!(alt.pairs.iter().all(|p| p.a % 2 == 0 && p.b == p.a + 1));
        let bad = PrecisionParams {
            z_bin_nm: f64::NAN,
            ..PrecisionParams::default()
        };
        assert!(repeat_precision(&ta, &tb, &bad).is_err());
    }

    /// The ideal Jaccard equals the Monte-Carlo Jaccard of [`score`] on estimates drawn with the bound's
    /// errors (σ growing as 1/√photons, some near the axial gate), and the closed form p/(2 − p).
    #[test]
    fn ideal_scores_match_monte_carlo_and_closed_form() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let bound = |photons: f64, _b: f64, _z: f64| {
            let k = (4000.0 / photons).sqrt();
            Some([30.0 * k, 40.0 * k, 220.0 * k])
        };
        let mut truth = Vec::new();
        for f in 0..400u32 {
            for j in 0..10 {
                let mut t = truth_at(f, 2000.0 + 3000.0 * f64::from(j), 5000.0, 0.0);
                t.photons = rng.gen_range(1000.0..5000.0);
                truth.push(t);
            }
        }
        let p = ScoreParams::default();
        let ideal = ideal_scores(&truth, &p, bound).unwrap();
        let found: Vec<Localization> = truth
            .iter()
            .map(|t| {
                let s = bound(t.photons, t.background, t.z_nm).unwrap();
                let n = |sd: f64, r: &mut ChaCha8Rng| Normal::new(0.0, sd).unwrap().sample(r);
                Localization::new(
                    t.frame,
                    t.x_nm + n(s[0], &mut rng),
                    t.y_nm + n(s[1], &mut rng),
                    t.z_nm + n(s[2], &mut rng),
                )
            })
            .collect();
        let mc = score(&truth, &found, &p).unwrap();
        assert!(ideal.jaccard < 95.0 && ideal.jaccard > 70.0, "{ideal:?}");
        assert!(
            (ideal.jaccard - mc.jaccard).abs() < 1.5,
            "ideal {} vs Monte Carlo {}",
            ideal.jaccard,
            mc.jaccard
        );
        assert_eq!(ideal.n_with_bound, truth.len());
        // One σ for all: J = p/(2 − p).
        let one = |_: f64, _: f64, _: f64| Some([100.0, 100.0, 400.0]);
        let q = gate_probability([100.0, 100.0, 400.0], 250.0, Some(500.0));
        let expect = 100.0 * q / (2.0 - q);
        let got = ideal_scores(&truth, &p, one).unwrap().jaccard;
        assert!((got - expect).abs() < 1e-9, "{got} vs {expect}");
        assert!(ideal_scores(&[], &p, one).is_err());
    }
}
