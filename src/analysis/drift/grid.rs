//! Fixed-radius neighbour search over 3D points: the points are sorted into square columns in x, y (side
//! ≥ the largest query radius, so a query visits 3 × 3 columns) and by z within a column (a query finds
//! its z range in each column by binary search). The column table is dense (no hashing) and the points
//! are copied in that order, so a query reads contiguous memory; repeated coordinates cost nothing
//! special (2D tables have z = 0 everywhere). Memory: a copy of the points plus one offset per column,
//! at most `4 n + 4096` columns (the columns are widened beyond the requested side for a sparse, wide
//! field, which keeps every query correct).

use rayon::prelude::*;

/// Points of a subset, sorted by column and z.
pub(crate) struct Grid {
    cell: f64,
    x0: f64,
    y0: f64,
    nx: usize,
    ny: usize,
    use_z: bool,
    /// Slot range of each column (`cy · nx + cx`): `start[c]..start[c + 1]`.
    start: Vec<u32>,
    /// Index (into the caller's points) of each slot.
    pub(crate) idx: Vec<u32>,
    /// Position of each slot.
    pub(crate) pos: Vec<[f64; 3]>,
}

impl Grid {
    /// Sorts the points `subset` of `pos` into columns of side at least `cell` (same unit as `pos`); z is
    /// ignored when `use_z` is false.
    pub(crate) fn new(
        pos: &[[f64; 3]],
        subset: impl Iterator<Item = u32>,
        cell: f64,
        use_z: bool,
    ) -> Self {
        let mut idx: Vec<u32> = subset.collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for &i in &idx {
            let p = &pos[i as usize];
            for a in 0..2 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if idx.is_empty() {
            lo = [0.0; 2];
            hi = [0.0; 2];
        }
        let (wx, wy) = ((hi[0] - lo[0]).max(0.0), (hi[1] - lo[1]).max(0.0));
        let max_cols = (4 * idx.len() + 4096) as f64;
        let mut cell = cell.max(1e-9);
        if (wx / cell + 1.0) * (wy / cell + 1.0) > max_cols {
            // Side s with (wx/s + 1)(wy/s + 1) ≤ max_cols: solve the quadratic in 1/s conservatively.
            cell = cell.max(((wx * wy / max_cols).sqrt()).max((wx + wy) / max_cols) * 2.0);
        }
        let nx = (wx / cell).floor() as usize + 1;
        let ny = (wy / cell).floor() as usize + 1;
        let col = |p: &[f64; 3]| {
            let cx = (((p[0] - lo[0]) / cell).floor() as usize).min(nx - 1);
            let cy = (((p[1] - lo[1]) / cell).floor() as usize).min(ny - 1);
            cy * nx + cx
        };
        let mut keyed: Vec<(u32, f64, u32)> = idx
            .iter()
            .map(|&i| {
                let p = &pos[i as usize];
                (col(p) as u32, if use_z { p[2] } else { 0.0 }, i)
            })
            .collect();
        keyed.par_sort_unstable_by(|a, b| {
            a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2))
        });
        let mut start = vec![0u32; nx * ny + 1];
        for k in &keyed {
            start[k.0 as usize + 1] += 1;
        }
        for c in 0..nx * ny {
            start[c + 1] += start[c];
        }
        idx = keyed.iter().map(|k| k.2).collect();
        Self {
            cell,
            x0: lo[0],
            y0: lo[1],
            nx,
            ny,
            use_z,
            start,
            pos: idx.iter().map(|&i| pos[i as usize]).collect(),
            idx,
        }
    }

    /// Number of points.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.idx.len()
    }

    /// Calls `f(slot, position)` for every point within distance `r ≤ cell` of `q` (z ignored unless
    /// `use_z`); `self.idx[slot]` is the point's index in the caller's array.
    pub(crate) fn for_each_within(
        &self,
        q: &[f64; 3],
        r: f64,
        mut f: impl FnMut(usize, &[f64; 3]),
    ) {
        let r2 = r * r;
        let cq = |v: f64, v0: f64| ((v - v0) / self.cell).floor();
        let (qx, qy) = (cq(q[0], self.x0), cq(q[1], self.y0));
        if !(qx.is_finite() && qy.is_finite()) {
            return;
        }
        let span = |c: f64, n: usize| {
            let lo = (c - 1.0).max(0.0);
            let hi = (c + 1.0).min(n as f64 - 1.0);
            (lo <= hi).then_some((lo as usize, hi as usize))
        };
        let (Some((x_lo, x_hi)), Some((y_lo, y_hi))) = (span(qx, self.nx), span(qy, self.ny))
        else {
            return;
        };
        for cy in y_lo..=y_hi {
            let row = cy * self.nx;
            if self.use_z {
                for cx in x_lo..=x_hi {
                    let (a, b) = (
                        self.start[row + cx] as usize,
                        self.start[row + cx + 1] as usize,
                    );
                    let col = &self.pos[a..b];
                    let first = col.partition_point(|p| p[2] < q[2] - r);
                    for (k, p) in col[first..].iter().enumerate() {
                        let dz = p[2] - q[2];
                        if dz > r {
                            break;
                        }
                        let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + dz * dz;
                        if d2 <= r2 {
                            f(a + first + k, p);
                        }
                    }
                }
            } else {
                // The columns of one row are contiguous.
                let (a, b) = (
                    self.start[row + x_lo] as usize,
                    self.start[row + x_hi + 1] as usize,
                );
                for (k, p) in self.pos[a..b].iter().enumerate() {
                    if (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) <= r2 {
                        f(a + k, p);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The grid finds exactly the points a brute-force scan finds, in 2D and 3D, including queries
    /// outside the points' box and a field wide enough to widen the columns.
    #[test]
    fn matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (use_z, width) in [(false, 500.0), (true, 500.0), (true, 1e6)] {
            let pos: Vec<[f64; 3]> = (0..2000)
                .map(|_| {
                    [
                        rng.gen::<f64>() * width,
                        rng.gen::<f64>() * 500.0,
                        if use_z { rng.gen::<f64>() * 200.0 } else { 0.0 },
                    ]
                })
                .collect();
            let g = Grid::new(&pos, (0..2000u32).filter(|i| i % 3 != 0), 30.0, use_z);
            assert_eq!(g.len(), 1333);
            for _ in 0..300 {
                let q = [
                    rng.gen::<f64>() * (width + 100.0) - 50.0,
                    rng.gen::<f64>() * 600.0 - 50.0,
                    rng.gen::<f64>() * 200.0,
                ];
                let r = rng.gen::<f64>() * 30.0;
                let mut got: Vec<u32> = Vec::new();
                g.for_each_within(&q, r, |s, p| {
                    assert_eq!(*p, pos[g.idx[s] as usize]);
                    got.push(g.idx[s]);
                });
                got.sort_unstable();
                let want: Vec<u32> = (0..2000u32)
                    .filter(|i| i % 3 != 0)
                    .filter(|&i| {
                        let p = pos[i as usize];
                        let dz = if use_z { p[2] - q[2] } else { 0.0 };
                        (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + dz * dz <= r * r
                    })
                    .collect();
                assert_eq!(got, want, "use_z {use_z}, width {width}");
            }
        }
    }
}
