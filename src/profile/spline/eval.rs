//! Evaluation of a spline PSF on a window or on runs of its pixels: the separable contraction in z, x and
//! y over the control rows the pixels use, in `f32` lanes, values and derivatives.

use super::lanes::{
    chunks8, clamp8, pad8, prefetch_segment, segment, select8, shifted_chunks8, src_plane,
    stencil8, strided_chunks8, write8, PREFETCH_ROWS,
};
use super::{SplinePsf, LANE_PAD};

/// Pixels `c0 … c1 − 1` of row `row` of a fit window (window coordinates, px): the unit of
/// the spline MLE's pixel masks (`SplinePsf::eval_runs_inline`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Run {
    /// Window row.
    pub row: u32,
    /// First column.
    pub c0: u32,
    /// One past the last column.
    pub c1: u32,
}

impl Run {
    /// Pixels in the run.
    #[inline(always)]
    pub fn len(&self) -> usize {
        (self.c1 - self.c0) as usize
    }

    /// Whether the run holds no pixel.
    pub fn is_empty(&self) -> bool {
        self.c1 <= self.c0
    }
}

/// Runs covering a whole `w × h` window, row by row.
pub fn full_runs(w: usize, h: usize, out: &mut Vec<Run>) {
    out.clear();
    out.extend((0..h as u32).map(|row| Run {
        row,
        c0: 0,
        c1: w as u32,
    }));
}

/// The uniform cubic B-spline basis at local coordinate `t ∈ [0, 1]`: weights of control points
/// `i − 1 … i + 2` of cell `i`, and their derivatives d/dt.
#[inline]
pub(super) fn basis(t: f64) -> ([f64; 4], [f64; 4]) {
    let t2 = t * t;
    let t3 = t2 * t;
    let s = 1.0 - t;
    (
        [
            s * s * s / 6.0,
            (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
            (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
            t3 / 6.0,
        ],
        [
            -0.5 * s * s,
            1.5 * t2 - 2.0 * t,
            -1.5 * t2 + t + 0.5,
            0.5 * t2,
        ],
    )
}

/// Buffers of [`SplinePsf::eval_window`]; grows once, then reused.
#[derive(Debug, Clone, Default)]
pub struct SplineScratch {
    /// Column range `[lo, hi)` of the pixels that use each control row ([`SplinePsf::eval_runs_inline`]).
    crange: Vec<(usize, usize)>,
    /// Runs covering the last whole window ([`SplinePsf::eval_window`]).
    full: Vec<Run>,
    /// z-contracted control rows (value, ∂/∂z) and their x contractions (value, ∂/∂x, ∂/∂z), in `f32`.
    t: Vec<f32>,
    tz: Vec<f32>,
    ux: Vec<f32>,
    udx: Vec<f32>,
    uz: Vec<f32>,
}

/// Values and derivatives of the PSF on a window (row-major, pixel `r·w + c`), in `f32` (the precision
/// of the stored coefficients and of the contractions).
#[derive(Debug, Clone, Default)]
pub struct PsfWindow {
    /// PSF value (fraction of the photons in the stack window landing in the pixel).
    pub v: Vec<f32>,
    /// ∂v/∂x of the emitter (per px).
    pub dx: Vec<f32>,
    /// ∂v/∂y of the emitter (per px).
    pub dy: Vec<f32>,
    /// ∂v/∂z of the emitter (per nm).
    pub dz: Vec<f32>,
}

impl PsfWindow {
    /// Resize all planes to `n` pixels.
    pub fn resize(&mut self, n: usize) {
        self.v.resize(n, 0.0);
        self.dx.resize(n, 0.0);
        self.dy.resize(n, 0.0);
        self.dz.resize(n, 0.0);
    }
}

impl SplinePsf {
    /// Model value at offset `(dx, dy)` px (pixel centre − emitter) and depth `z` (nm); 0 outside the window.
    pub fn value(&self, dx: f64, dy: f64, z: f64) -> f64 {
        let mut s = SplineScratch::default();
        let mut out = PsfWindow::default();
        // A 1×1 window whose pixel centre is at (0.5, 0.5) with the emitter at (0.5 − dx, 0.5 − dy).
        self.eval_window(0.5 - dx, 0.5 - dy, z, 0, 0, 1, 1, &mut out, &mut s);
        f64::from(out.v[0])
    }

    /// Evaluate the PSF and its derivatives on a `w × h` window whose pixel `(r, c)` has its centre at
    /// `(col0 + c + 0.5, row0 + r + 0.5)` px, for an emitter at `(x, y)` px and depth `z_nm` (clamped to the
    /// planes' range; ∂/∂z is that of the end plane outside it). Pixels outside the sampled window get 0.
    #[allow(clippy::too_many_arguments)]
    pub fn eval_window(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        self.eval_window_dispatch::<true>(x, y, z_nm, col0, row0, w, h, out, s);
    }

    /// [`Self::eval_runs_dispatch`] on runs covering the whole window (kept in the scratch), whose output is
    /// then row-major: the body of [`Self::eval_window`] (`DERIVS`) and [`Self::eval_values`].
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) fn eval_window_dispatch<const DERIVS: bool>(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        let mut runs = std::mem::take(&mut s.full);
        if runs.len() != h || runs.first().is_some_and(|r| r.c1 as usize != w) {
            full_runs(w, h, &mut runs);
        }
        self.eval_runs_dispatch::<DERIVS>(x, y, z_nm, col0, row0, w, h, &runs, out, s);
        s.full = runs;
    }

    /// [`Self::eval_runs_inline`] by its AVX2 instance when the CPU has AVX2, else the portable one (the
    /// same values; the joint fit inlines the body into its own AVX2 instance instead).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) fn eval_runs_dispatch<const DERIVS: bool>(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        runs: &[Run],
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        crate::util::simd::dispatch(
            #[inline(always)]
            || self.eval_runs_inline::<DERIVS>(x, y, z_nm, col0, row0, w, h, runs, out, s),
        );
    }

    /// As [`Self::eval_window`] but only the values `out.v` (the derivative planes are left as they were):
    /// a third of the work.
    #[allow(clippy::too_many_arguments)]
    pub fn eval_values(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        self.eval_window_dispatch::<false>(x, y, z_nm, col0, row0, w, h, out, s);
    }

    /// As [`Self::eval_values`] but only on the pixels of `runs` (row-sorted, non-overlapping runs of the
    /// `w × h` window whose first pixel is `(col0, row0)`): `out.v` holds their values, run after run
    /// (`Σ (c1 − c0)` values; each equal to the whole window's value at that pixel).
    #[allow(clippy::too_many_arguments)]
    pub fn eval_values_runs(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        runs: &[Run],
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        self.eval_runs_dispatch::<false>(x, y, z_nm, col0, row0, w, h, runs, out, s);
    }

    /// As [`Self::eval_window`] (values only unless `DERIVS`) but only on the pixels of `runs` (row-sorted, non-overlapping runs of
    /// a `w × h` window whose first pixel is `(col0, row0)`): the outputs are compact, run after run, `Σ
    /// (c1 − c0)` values. The z and x contractions are done once per control row, over the columns that the
    /// runs of the four pixel rows using it need. The loops work in whole 8-lane chunks of pixel columns
    /// (`[f32; 8]` arrays: one AVX2 instruction each, no branches — the clamp of negative values is a
    /// select — and no scalar remainder loop; masks have ≈ 20-pixel runs and ≈ 25-column control rows, where
    /// the compiler's remainder loops did most of the work); the output is only zero-filled when part of a
    /// run lies outside the sampled box.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(crate) fn eval_runs_inline<const DERIVS: bool>(
        &self,
        x: f64,
        y: f64,
        z_nm: f64,
        col0: i64,
        row0: i64,
        w: usize,
        h: usize,
        runs: &[Run],
        out: &mut PsfWindow,
        s: &mut SplineScratch,
    ) {
        let n: usize = runs.iter().map(|r| r.len()).sum();
        if DERIVS {
            out.resize(n);
        } else {
            out.v.resize(n, 0.0);
        }
        let zero_all = |out: &mut PsfWindow| {
            out.v[..n].fill(0.0);
            if DERIVS {
                out.dx[..n].fill(0.0);
                out.dy[..n].fill(0.0);
                out.dz[..n].fill(0.0);
            }
        };
        if !(x.is_finite() && y.is_finite() && z_nm.is_finite()) {
            zero_all(out);
            return;
        }
        let ex = self.nx + 2;
        let wz = ((z_nm - self.z0_nm) / self.dz_nm).clamp(0.0, (self.nz - 1) as f64);
        let kz = (wz.floor() as usize).min(self.nz - 2);
        let (bz, mut dbz) = basis(wz - kz as f64);
        for d in &mut dbz {
            *d /= self.dz_nm;
        }
        let u0 = col0 as f64 + self.origin_px.1 - x;
        let v0 = row0 as f64 + self.origin_px.0 - y;
        let (fu, fv) = (u0.floor(), v0.floor());
        let (bx, dbx) = basis(u0 - fu);
        let (by, dby) = basis(v0 - fv);
        let (iu0, iv0) = (fu as i64, fv as i64);
        // Valid pixel columns: 0 ≤ iu0 + c ≤ nx − 2 (control columns iu0 + c … iu0 + c + 3); rows likewise.
        let c_lo = (-iu0).max(0);
        let c_hi = (self.nx as i64 - 2 - iu0).min(w as i64 - 1);
        let r_lo = (-iv0).max(0);
        let r_hi = (self.ny as i64 - 2 - iv0).min(h as i64 - 1);
        if c_lo > c_hi || r_lo > r_hi {
            zero_all(out);
            return;
        }
        let (c_lo, c_hi1) = (c_lo as usize, (c_hi + 1) as usize);
        let (r_lo, r_hi) = (r_lo as usize, r_hi as usize);
        // Control rows 0 … h + 2 (relative; extended index iv0 + q): the column range their pixels need.
        s.crange.clear();
        s.crange.resize(h + 3, (usize::MAX, 0));
        let mut clipped = false;
        for r in runs {
            let (row, a, b) = (
                r.row as usize,
                (r.c0 as usize).max(c_lo),
                (r.c1 as usize).min(c_hi1),
            );
            if row < r_lo || row > r_hi || a >= b {
                clipped = true;
                continue;
            }
            clipped |= a > r.c0 as usize || b < r.c1 as usize;
            for q in &mut s.crange[row..row + 4] {
                q.0 = q.0.min(a);
                q.1 = q.1.max(b);
            }
        }
        if clipped {
            zero_all(out);
        }
        let stride = w + 3;
        let m = (h + 3) * stride + LANE_PAD;
        // Grown only, never shrunk: a scratch serves fit windows and larger images in turn, and resizing
        // down and up again zero-filled the difference every time (every value used is written first).
        for b in [&mut s.t, &mut s.ux] {
            if b.len() < m {
                b.resize(m, 0.0);
            }
        }
        if DERIVS {
            for b in [&mut s.tz, &mut s.udx, &mut s.uz] {
                if b.len() < m {
                    b.resize(m, 0.0);
                }
            }
        }
        let pe = ex * (self.ny + 2);
        // The contractions run in `f32` (the precision of the stored coefficients; 8 lanes per AVX2
        // instruction instead of 4): the model's rounding, ≈ 1e-7 of the peak, is far below any photon
        // noise, and the likelihood sums of the fit stay in `f64`.
        let f = |w: [f64; 4]| w.map(|v| v as f32);
        let (bz, dbz, bx, dbx, by, dby) = (f(bz), f(dbz), f(bx), f(dbx), f(by), f(dby));
        // The coefficients of one depth cell are four planes of ≈ 100 kB, and consecutive fits are at
        // unrelated depths: the first evaluation of a fit reads them from memory. Each control row's four
        // short segments are requested `PREFETCH_ROWS` rows ahead, so that those misses overlap the
        // contractions of the rows before (no effect on the values).
        // Long rows (whole windows: the neighbour canvas) are left to the hardware prefetcher, which
        // follows them well; there the hints only cost issue slots and fill buffers. (Plain functions, not
        // closures: closures are not reliably inlined into the AVX2 instances.)
        for q in 0..PREFETCH_ROWS {
            prefetch_segment(&self.coef, &s.crange, q, (iv0, iu0), ex, kz * pe, pe);
        }
        for q in 0..s.crange.len() {
            prefetch_segment(
                &self.coef,
                &s.crange,
                q + PREFETCH_ROWS,
                (iv0, iu0),
                ex,
                kz * pe,
                pe,
            );
            let Some((o, ncx)) = segment(&s.crange, q, (iv0, iu0), ex) else {
                continue;
            };
            // 1. Contract z over control columns lo … hi + 2 of this control row (the `ncx` from `o`):
            // value and ∂/∂z in one pass over the 4 planes.
            let (lo, hi) = s.crange[q];
            let base = q * stride + lo;
            // Whole 8-lane chunks: the last one reads up to 7 coefficients past the row (the next row's, or
            // the padding) and writes as far into the buffers' slack; those columns are never used.
            let n8 = pad8(ncx);
            let k8 = n8 / 8;
            let (c0, c1, c2, c3) = (
                chunks8(src_plane(&self.coef, kz * pe + o, n8), k8),
                chunks8(src_plane(&self.coef, (kz + 1) * pe + o, n8), k8),
                chunks8(src_plane(&self.coef, (kz + 2) * pe + o, n8), k8),
                chunks8(src_plane(&self.coef, (kz + 3) * pe + o, n8), k8),
            );
            let t = &mut s.t[base..base + n8].as_chunks_mut::<8>().0[..k8];
            if DERIVS {
                let tz = &mut s.tz[base..base + n8].as_chunks_mut::<8>().0[..k8];
                for j in 0..k8 {
                    t[j] = stencil8(bz, &c0[j], &c1[j], &c2[j], &c3[j]);
                    tz[j] = stencil8(dbz, &c0[j], &c1[j], &c2[j], &c3[j]);
                }
            } else {
                for j in 0..k8 {
                    t[j] = stencil8(bz, &c0[j], &c1[j], &c2[j], &c3[j]);
                }
            }
            // 2. Contract x for pixel columns lo … hi − 1 (whole chunks, reading ≤ 10 values past them).
            let ncol = hi - lo;
            let n8 = pad8(ncol);
            let k8 = n8 / 8;
            let (t0, t1, t2, t3) = shifted_chunks8(&s.t, base, k8);
            let ux = &mut s.ux[base..base + n8].as_chunks_mut::<8>().0[..k8];
            if DERIVS {
                let udx = &mut s.udx[base..base + n8].as_chunks_mut::<8>().0[..k8];
                for j in 0..k8 {
                    ux[j] = stencil8(bx, &t0[j], &t1[j], &t2[j], &t3[j]);
                    udx[j] = stencil8(dbx, &t0[j], &t1[j], &t2[j], &t3[j]);
                }
                let (t0, t1, t2, t3) = shifted_chunks8(&s.tz, base, k8);
                let uz = &mut s.uz[base..base + n8].as_chunks_mut::<8>().0[..k8];
                for j in 0..k8 {
                    uz[j] = stencil8(bx, &t0[j], &t1[j], &t2[j], &t3[j]);
                }
            } else {
                for j in 0..k8 {
                    ux[j] = stencil8(bx, &t0[j], &t1[j], &t2[j], &t3[j]);
                }
            }
        }
        // 3. Contract y into the run pixels. Emitter derivatives are −∂/∂u, −∂/∂v. A PSF is not negative:
        // undershoot of the interpolant (or of a noisy, background-subtracted stack) is clamped to 0, with
        // zero derivatives, so that no pixel has a spuriously tiny expectation with a finite slope (which
        // would dominate Poisson weights 1/μ).
        //
        // Whole 8-lane chunks of the inputs (reading ≤ 7 values past a run in the buffers' slack). Without
        // clipping, the outputs get whole chunks too: the last one spills ≤ 7 values into the next run's
        // place, which that run then overwrites (runs are written in output order), and past the last run
        // into 8 values of slack (removed below). With clipping (pixels outside the sampled box, which
        // must keep the zeros of `zero_all`) each run gets exactly its values (`write8!`'s partial chunk).
        let pad = !clipped;
        if pad {
            out.v.resize(n + 8, 0.0);
            if DERIVS {
                for b in [&mut out.dx, &mut out.dy, &mut out.dz] {
                    b.resize(n + 8, 0.0);
                }
            }
        }
        let mut k0 = 0;
        for r in runs {
            let len = r.len();
            let (row, a, b) = (
                r.row as usize,
                (r.c0 as usize).max(c_lo),
                (r.c1 as usize).min(c_hi1),
            );
            if row < r_lo || row > r_hi || a >= b {
                k0 += len;
                continue;
            }
            let o = k0 + (a - r.c0 as usize);
            k0 += len;
            let ncol = b - a;
            let base = row * stride + a;
            let k8 = pad8(ncol) / 8;
            let wl = if pad { 8 * k8 } else { ncol };
            let (a0, a1, a2, a3) = strided_chunks8(&s.ux, base, stride, k8);
            write8!(&mut out.v[o..o + wl], |j| clamp8(stencil8(
                by, &a0[j], &a1[j], &a2[j], &a3[j]
            )));
            if !DERIVS {
                continue;
            }
            // Separate loops, each a select on the clamped value (recomputed for a partial last chunk,
            // whose lanes past the run `out` does not hold).
            let ov = &out.v[o..o + wl];
            let (vc, _) = ov.as_chunks::<8>();
            // (Whole chunks only in `out.v` when padded: then no chunk needs the recomputation.)
            let l = k8 - 1;
            let last = if pad {
                [0.0; 8]
            } else {
                clamp8(stencil8(by, &a0[l], &a1[l], &a2[l], &a3[l]))
            };
            let (b0, b1, b2, b3) = strided_chunks8(&s.udx, base, stride, k8);
            write8!(&mut out.dx[o..o + wl], |j| select8(
                if j < vc.len() { vc[j] } else { last },
                stencil8(by, &b0[j], &b1[j], &b2[j], &b3[j]),
                true
            ));
            write8!(&mut out.dy[o..o + wl], |j| select8(
                if j < vc.len() { vc[j] } else { last },
                stencil8(dby, &a0[j], &a1[j], &a2[j], &a3[j]),
                true
            ));
            let (b0, b1, b2, b3) = strided_chunks8(&s.uz, base, stride, k8);
            write8!(&mut out.dz[o..o + wl], |j| select8(
                if j < vc.len() { vc[j] } else { last },
                stencil8(by, &b0[j], &b1[j], &b2[j], &b3[j]),
                false
            ));
        }
        if pad {
            out.v.truncate(n);
            if DERIVS {
                for b in [&mut out.dx, &mut out.dy, &mut out.dz] {
                    b.truncate(n);
                }
            }
        }
    }
}
