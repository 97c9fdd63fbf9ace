//! Fixed-radius neighbour search over 3D points: a uniform cell hash (cell side ≥ the largest query
//! radius, so a query visits at most 3 × 3 × 3 cells). Unlike a bucketed k-d tree it has no limit on
//! repeated coordinates (2D tables have z = 0 everywhere). Memory: one index per point plus one map entry
//! per occupied cell.

use std::collections::HashMap;

/// Points of a subset binned by cell.
pub(crate) struct Grid {
    cell: f64,
    use_z: bool,
    ranges: HashMap<[i32; 3], (u32, u32)>,
    /// Point indices sorted by cell.
    idx: Vec<u32>,
}

fn key(p: &[f64; 3], cell: f64, use_z: bool) -> [i32; 3] {
    let k = |v: f64| (v / cell).floor().clamp(-1e9, 1e9) as i32;
    [k(p[0]), k(p[1]), if use_z { k(p[2]) } else { 0 }]
}

impl Grid {
    /// Bins the points `subset` of `pos` into cells of side `cell` (same unit as `pos`); z is ignored when
    /// `use_z` is false.
    pub(crate) fn new(
        pos: &[[f64; 3]],
        subset: impl Iterator<Item = u32>,
        cell: f64,
        use_z: bool,
    ) -> Self {
        let mut keyed: Vec<([i32; 3], u32)> = subset
            .map(|i| (key(&pos[i as usize], cell, use_z), i))
            .collect();
        keyed.sort_unstable();
        let mut ranges = HashMap::with_capacity(keyed.len() / 4 + 1);
        let mut start = 0usize;
        for i in 1..=keyed.len() {
            if i == keyed.len() || keyed[i].0 != keyed[start].0 {
                ranges.insert(keyed[start].0, (start as u32, i as u32));
                start = i;
            }
        }
        Self {
            cell,
            use_z,
            ranges,
            idx: keyed.into_iter().map(|(_, i)| i).collect(),
        }
    }

    /// Calls `f(j)` for every binned point `j` within distance `r ≤ cell` of `q` (z ignored unless
    /// `use_z`).
    pub(crate) fn for_each_within(
        &self,
        pos: &[[f64; 3]],
        q: &[f64; 3],
        r: f64,
        mut f: impl FnMut(u32),
    ) {
        let k = key(q, self.cell, self.use_z);
        let r2 = r * r;
        let dz_range = if self.use_z { -1..=1 } else { 0..=0 };
        for dz in dz_range {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let c = [k[0] + dx, k[1] + dy, k[2] + dz];
                    let Some(&(a, b)) = self.ranges.get(&c) else {
                        continue;
                    };
                    for &j in &self.idx[a as usize..b as usize] {
                        let p = &pos[j as usize];
                        let mut d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
                        if self.use_z {
                            d2 += (p[2] - q[2]).powi(2);
                        }
                        if d2 <= r2 {
                            f(j);
                        }
                    }
                }
            }
        }
    }
}
