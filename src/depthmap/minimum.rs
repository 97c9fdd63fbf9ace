//! The streaming per-pixel minimum over depths and its sub-step refinement (module docs): the cost curve is
//! never stored; each pixel keeps its minimum, the costs on either side of it and the running sum, and the
//! depth is refined by the vertex of a least-squares parabola whose predicted noise is also given here.

/// Most costs kept on each side of the running minimum for the sub-step fit.
pub(super) const SIDE: usize = 8;

/// Streaming per-pixel reduction over depths: the minimum, the [`SIDE`] costs on either side of it (NaN past
/// the sweep ends), the running sum and the intensity candidate at the minimum.
#[derive(Clone, Copy)]
pub(super) struct Px {
    /// Smallest cost so far.
    pub(super) best: f32,
    /// Depth index of the smallest cost.
    pub(super) j: u32,
    /// Costs at `j − SIDE … j − 1`.
    pub(super) lo: [f32; SIDE],
    /// Costs at `j + 1 … j + SIDE`.
    pub(super) hi: [f32; SIDE],
    /// Ring of the last `SIDE` costs seen: the cost of depth `j'` at `j' mod SIDE`.
    prev: [f32; SIDE],
    /// Sum of all costs seen.
    pub(super) sum: f32,
    /// Intensity candidate at the minimum.
    pub(super) inten: f32,
    /// How many costs after the minimum are still to be recorded.
    need: u8,
}

impl Px {
    /// A pixel before any depth.
    pub(super) fn new() -> Px {
        Px {
            best: f32::INFINITY,
            j: 0,
            lo: [f32::NAN; SIDE],
            hi: [f32::NAN; SIDE],
            prev: [f32::NAN; SIDE],
            sum: 0.0,
            inten: f32::NAN,
            need: 0,
        }
    }

    /// Record cost `f` and intensity candidate `comp` of depth `j` (depths in increasing order).
    #[inline]
    pub(super) fn update(&mut self, j: u32, f: f32, comp: f32) {
        if self.need > 0 {
            self.hi[SIDE - self.need as usize] = f;
            self.need -= 1;
        }
        if f < self.best {
            self.best = f;
            self.j = j;
            // Unwritten ring slots (j < SIDE) are still NaN.
            for (i, v) in self.lo.iter_mut().enumerate() {
                *v = self.prev[(j as usize + i) % SIDE];
            }
            self.hi = [f32::NAN; SIDE];
            self.need = SIDE as u8;
            self.inten = comp;
        }
        self.sum += f;
        self.prev[j as usize % SIDE] = f;
    }

    /// Sub-step offset of the minimum (in sweep steps): vertex of the least-squares parabola through the
    /// minimum and up to `n` (≤ [`SIDE`]) costs on each side (fewer at the sweep ends, at least one); 0 if
    /// there is no neighbour on one side or the fitted curvature is not positive. Clamped to ±`limit`.
    /// Also returns the fitted curvature `a` (cost per step²) and the number `k` of costs used per side.
    pub(super) fn vertex(&self, n: usize, limit: f64) -> (f64, f64, usize) {
        let mut k = 0;
        while k < n.min(SIDE)
            && self.lo[SIDE - 1 - k].is_finite()
            && self.hi[k].is_finite()
            && self.lo[SIDE - 1 - k] < f32::MAX
            && self.hi[k] < f32::MAX
        {
            k += 1;
        }
        if k == 0 {
            return (0.0, 0.0, 0);
        }
        // f ≈ c + b·x + a·x² on x = −k … k.
        let (mut s0, mut s2, mut s4, mut sf, mut sxf, mut sx2f) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for i in 0..=2 * k {
            let x = i as f64 - k as f64;
            let f = f64::from(if i < k {
                self.lo[SIDE - k + i]
            } else if i == k {
                self.best
            } else {
                self.hi[i - k - 1]
            });
            s0 += 1.0;
            s2 += x * x;
            s4 += x * x * x * x;
            sf += f;
            sxf += x * f;
            sx2f += x * x * f;
        }
        let a = (s0 * sx2f - s2 * sf) / (s0 * s4 - s2 * s2);
        let b = sxf / s2;
        if a > 0.0 {
            ((-b / (2.0 * a)).clamp(-limit, limit), a, k)
        } else {
            (0.0, a, k)
        }
    }
}

/// Predicted sd (nm) of a cost-curve vertex (module docs): the least-squares parabola over ±`k` steps with
/// curvature `curv` (cost per step²) through a minimum cost `best` whose noise has the correlation area
/// `corr_area` (px²) in an aggregation support of `n_eff` px: sd(b) = σ_f/√Σx², sd(−b/2a) ≈ sd(b)/(2a).
/// Infinite without a parabola.
pub(super) fn vertex_sd(
    best: f32,
    corr_area: f64,
    n_eff: f64,
    curv: f64,
    k: usize,
    step_nm: f64,
) -> f32 {
    if !(curv > 0.0 && k > 0) {
        return f32::INFINITY;
    }
    let sf = f64::from(best).max(0.0) * (2.0 * corr_area / n_eff).sqrt();
    let sx2 = (k * (k + 1) * (2 * k + 1)) as f64 / 3.0;
    (sf / sx2.sqrt() / (2.0 * curv) * step_nm) as f32
}
