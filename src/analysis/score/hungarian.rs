//! [`Hungarian`]: an exact solver for the rectangular linear assignment problem (Kuhn–Munkres with
//! potentials and shortest augmenting paths), reused across frames so repeated solves allocate nothing.

use super::ScoreError;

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
