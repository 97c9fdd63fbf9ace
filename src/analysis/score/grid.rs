//! Fixed-radius neighbour search on a uniform grid of square cells over (frame, x, y), shared by the
//! truth matcher and the repeat-acquisition pairing.

use std::collections::HashMap;

/// Uniform grid of square cells (side `cell` nm) over (frame, x, y), for fixed-radius neighbour queries:
/// every point within `cell` of a query lies in the 3×3 cells around it.
pub(super) struct Grid {
    cell: f64,
    cells: HashMap<(u32, i64, i64), Vec<usize>>,
}

impl Grid {
    /// Builds the grid from `(index, frame, x, y)`; points must have finite x, y.
    pub(super) fn new(cell: f64, points: impl Iterator<Item = (usize, u32, f64, f64)>) -> Self {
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
    pub(super) fn near(&self, frame: u32, x: f64, y: f64, mut f: impl FnMut(usize)) {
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
