//! Model evaluation: the planned fitter ([`JointFitter`]), its fit windows and pixels, the expected counts
//! and the objective with its gradient and Fisher matrix in the spline's own derivative basis.

use std::sync::Arc;

use nalgebra::{Matrix6, Vector6};

use super::masks::MaskTemplates;
use super::sums::{fisher_sums, nll_sum};
use super::{ChannelGeometry, JointWindows, MleError, MleOptions, MleScratch, N_PARAMS};
use crate::profile::spline::{full_runs, Run, SplineModel};
use crate::util::simd::hsum4;

/// A planned joint fitter: spline model, geometry and options (immutable, shared across threads).
pub struct JointFitter<G: ChannelGeometry> {
    pub(super) model: Arc<SplineModel>,
    pub(super) geometry: G,
    pub(super) opts: MleOptions,
    pub(super) masks: Option<MaskTemplates>,
}

/// The chain rule `T` from one channel's spline basis `r = (∂P/∂x_img, ∂P/∂y_img, ∂P/∂z, P, 1)` to the
/// parameters `(x, y, z, N, b_c)` (rows): photons `nf = N·f_c` in the channel, split `fc`, image-centre
/// Jacobian `jac` ([`Centre`]).
#[inline(always)]
pub(super) fn chain_rule(nf: f64, fc: f64, jac: &[[f64; 3]; 2]) -> [[f64; 5]; 5] {
    [
        [nf * jac[0][0], nf * jac[1][0], 0.0, 0.0, 0.0],
        [nf * jac[0][1], nf * jac[1][1], 0.0, 0.0, 0.0],
        [nf * jac[0][2], nf * jac[1][2], nf, 0.0, 0.0],
        [0.0, 0.0, 0.0, fc, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0],
    ]
}

/// Objective state at one parameter vector.
#[derive(Debug, Clone, Copy)]
pub(super) struct Eval {
    /// Parameters of the evaluation.
    pub(super) at: [f64; N_PARAMS],
    /// The objective: `Σ_c hd_c / F²` (negative log-likelihood up to a constant of the data).
    pub(super) nll: f64,
    /// Per channel the half deviance `Σ μ − d' + d' ln(d'/μ)` over the fit's pixels (unscaled).
    pub(super) hd: [f64; 2],
    pub(super) g: Vector6<f64>,
    pub(super) h: Matrix6<f64>,
}

impl Eval {
    /// A zero evaluation at `at` (before the first one).
    pub(super) fn zero(at: [f64; N_PARAMS]) -> Self {
        Self {
            at,
            nll: 0.0,
            hd: [0.0; 2],
            g: Vector6::zeros(),
            h: Matrix6::zeros(),
        }
    }
}

impl<G: ChannelGeometry> JointFitter<G> {
    /// Plan a fitter.
    ///
    /// # Errors
    /// Invalid options; a window larger than the spline's sample window.
    pub fn new(model: Arc<SplineModel>, geometry: G, opts: MleOptions) -> Result<Self, MleError> {
        opts.validate()?;
        for c in 0..2 {
            let (nx, ny) = model.psf[c].window_px();
            if opts.window_px > nx.min(ny) {
                return Err(MleError::Options(format!(
                    "fit window {} px is larger than the PSF model's {}×{} px",
                    opts.window_px, nx, ny
                )));
            }
        }
        let masks = (opts.mask_pixels > 0).then(|| MaskTemplates::build(&model, opts.mask_pixels));
        Ok(Self {
            model,
            geometry,
            opts,
            masks,
        })
    }

    /// The options.
    pub fn options(&self) -> &MleOptions {
        &self.opts
    }

    /// The spline model.
    pub fn model(&self) -> &SplineModel {
        &self.model
    }

    /// The geometry.
    pub fn geometry(&self) -> &G {
        &self.geometry
    }

    /// Allocate per-thread buffers.
    pub fn scratch(&self) -> MleScratch {
        let n = self.opts.window_px * self.opts.window_px;
        MleScratch {
            win: [Vec::with_capacity(n), Vec::with_capacity(n)],
            ..MleScratch::default()
        }
    }

    /// Corner (col, row) of the fit window of channel `c` for an emitter at reference `(x, y)`, depth `z`, in
    /// a channel region of `width × height` px: centred on the spline's sample box placed at the predicted
    /// image (the box sits on the PSF's bulk, which for a cubic mask lies far to one side of the emitter;
    /// the box's centre is the emitter when its origin is the box centre), moved inside the region.
    /// `None` if the region is smaller than the window.
    pub fn window_corner(
        &self,
        c: usize,
        x: f64,
        y: f64,
        z: f64,
        width: usize,
        height: usize,
    ) -> Option<(i64, i64)> {
        let w = self.opts.window_px;
        if width < w || height < w {
            return None;
        }
        let (p, _) = self.geometry.centres(x, y, z)[c];
        if !(p.0.is_finite() && p.1.is_finite()) {
            return None;
        }
        let (nx, ny) = self.model.psf[c].window_px();
        let (oy, ox) = self.model.psf[c].origin_px();
        let (bx, by) = (p.0 + 0.5 * nx as f64 - ox, p.1 + 0.5 * ny as f64 - oy);
        let half = (w / 2) as i64;
        let col = (bx.floor() as i64 - half).clamp(0, (width - w) as i64);
        let row = (by.floor() as i64 - half).clamp(0, (height - w) as i64);
        Some((col, row))
    }

    /// Expected photoelectrons `μ` of both windows (corners `corner`, side `side`) for parameters `p`
    /// (without read noise), into `out[c]` (resized to `side²`).
    pub fn expected(
        &self,
        p: &[f64; N_PARAMS],
        corner: [(i64, i64); 2],
        side: usize,
        out: &mut [Vec<f64>; 2],
        s: &mut MleScratch,
    ) {
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        for c in 0..2 {
            let ((px, py), _) = centres[c];
            self.model.psf[c].eval_values(
                px,
                py,
                p[2],
                corner[c].0,
                corner[c].1,
                side,
                side,
                &mut s.psf[c],
                &mut s.spline,
            );
            let nf = p[3] * self.frac(c);
            out[c].clear();
            out[c].extend(s.psf[c].v.iter().map(|&v| nf * f64::from(v) + p[4 + c]));
        }
    }

    /// The model of channel `c` (image centre `(px, py)`, depth `z`) on the current fit pixels (`s.runs[c]`
    /// of window `w`) into `s.psf[c]`, with derivatives if `DERIVS`.
    #[inline(always)]
    pub(super) fn eval_fit_pixels<const DERIVS: bool>(
        &self,
        c: usize,
        w: &JointWindows,
        (px, py): (f64, f64),
        z: f64,
        s: &mut MleScratch,
    ) {
        self.model.psf[c].eval_runs_inline::<DERIVS>(
            px,
            py,
            z,
            w.corner[c].0,
            w.corner[c].1,
            w.side,
            w.side,
            &s.runs[c],
            &mut s.psf[c],
            &mut s.spline,
        );
    }

    /// Photons and backgrounds by linear least squares at fixed position `(x, y, z)`; with `DERIVS` the
    /// model windows keep the derivatives there too (for an [`Self::lm`] starting at this position).
    #[inline(always)]
    pub(super) fn linear_init<const DERIVS: bool>(
        &self,
        w: &JointWindows,
        x: f64,
        y: f64,
        z: f64,
        s: &mut MleScratch,
    ) -> [f64; 3] {
        let centres = self.geometry.centres(x, y, z);
        // Normal equations of d = N·f_c·v + b_c: unknowns (N, b1, b2).
        let mut a = nalgebra::Matrix3::<f64>::zeros();
        let mut r = nalgebra::Vector3::<f64>::zeros();
        for c in 0..2 {
            let fc = self.frac(c);
            let (p, _) = centres[c];
            let n = s.npx[c];
            self.eval_fit_pixels::<DERIVS>(c, w, p, z, s);
            // d − known = d' − add when d + v ≥ 0 (the data of the fit); sums in 4 lanes.
            let v = &s.psf[c].v[..n];
            let (dd, add) = (&s.dd[c][..n], &s.add[c][..n]);
            let var = self.uniform_var(w, c);
            let (mut suu, mut su, mut sud, mut sd) = ([0.0; 4], [0.0; 4], [0.0; 4], [0.0; 4]);
            let (vc, vt) = v.as_chunks::<4>();
            let (dc, dt) = dd.as_chunks::<4>();
            let (ac, at) = add.as_chunks::<4>();
            for ((v, d), a) in vc.iter().zip(dc).zip(ac) {
                for l in 0..4 {
                    let u = fc * f64::from(v[l]);
                    let d = d[l] - a[l] + var;
                    suu[l] += u * u;
                    su[l] += u;
                    sud[l] += u * d;
                    sd[l] += d;
                }
            }
            for ((v, d), a) in vt.iter().zip(dt).zip(at) {
                let u = fc * f64::from(*v);
                let d = d - a + var;
                suu[0] += u * u;
                su[0] += u;
                sud[0] += u * d;
                sd[0] += d;
            }
            a[(0, 0)] += hsum4(suu);
            a[(0, 1 + c)] += hsum4(su);
            a[(1 + c, 1 + c)] += n as f64;
            r[0] += hsum4(sud);
            r[1 + c] += hsum4(sd);
        }
        a[(1, 0)] = a[(0, 1)];
        a[(2, 0)] = a[(0, 2)];
        let sol = a.try_inverse().map(|ai| ai * r);
        match sol {
            Some(v) if v.iter().all(|t| t.is_finite()) => {
                [v[0].max(1.0), v[1].max(1e-6), v[2].max(1e-6)]
            }
            _ => [1.0, 1e-6, 1e-6],
        }
    }

    /// The uniform part of channel `c`'s read-noise variance inside `add` (0 with a map: then the map's
    /// pixel is in `add` and `d'` alike, and `d' − add` is `d − known` up to the clamp at 0).
    #[inline(always)]
    pub(super) fn uniform_var(&self, w: &JointWindows, c: usize) -> f64 {
        if w.var_map[c].is_some() {
            0.0
        } else {
            w.var_e2[c]
        }
    }

    /// Fill the per-fit arrays `d'` and `v + known` of both channels (see [`MleScratch`]) on the pixels of
    /// the current runs, in run order.
    #[inline(always)]
    pub(super) fn prepare(&self, w: &JointWindows, s: &mut MleScratch) {
        let side = w.side;
        for c in 0..2 {
            let (dd, add) = (&mut s.dd[c], &mut s.add[c]);
            dd.clear();
            add.clear();
            for r in &s.runs[c] {
                let o = r.row as usize * side;
                let (a, b) = (o + r.c0 as usize, o + r.c1 as usize);
                match w.var_map[c] {
                    Some(m) => {
                        dd.extend(
                            w.data[c][a..b]
                                .iter()
                                .zip(&m[a..b])
                                .map(|(&d, &v)| (f64::from(d) + f64::from(v)).max(0.0)),
                        );
                        add.extend(m[a..b].iter().map(|&v| f64::from(v)));
                    }
                    None => {
                        let v = w.var_e2[c];
                        dd.extend(w.data[c][a..b].iter().map(|&d| (f64::from(d) + v).max(0.0)));
                        add.resize(add.len() + (b - a), v);
                    }
                }
                if let Some(k) = w.known[c] {
                    let n0 = add.len() - (b - a);
                    for (a, &k) in add[n0..].iter_mut().zip(&k[a..b]) {
                        *a += f64::from(k);
                    }
                }
            }
            s.npx[c] = dd.len();
            s.dd32[c].clear();
            s.dd32[c].extend(dd.iter().map(|&v| v as f32));
            s.add32[c].clear();
            s.add32[c].extend(add.iter().map(|&v| v as f32));
        }
    }

    /// Choose the pixels of the fit for an emitter starting at `(x, y, z)`: the whole windows without
    /// masks; otherwise per channel the template mask of the nearest depth and signal-to-background level
    /// (background from the window's border, photons from its excess), moved onto the predicted image.
    #[inline(always)]
    pub(super) fn select_mask(&self, w: &JointWindows, x: f64, y: f64, z: f64, s: &mut MleScratch) {
        let side = w.side;
        let Some(masks) = &self.masks else {
            for c in 0..2 {
                if s.runs[c].len() != side
                    || s.runs[c].first().is_some_and(|r| r.c1 as usize != side)
                {
                    full_runs(side, side, &mut s.runs[c]);
                }
            }
            return;
        };
        let centres = self.geometry.centres(x, y, z);
        for c in 0..2 {
            let d = w.data[c];
            // Row sums of the excess `d − known` (f32 lanes within a row, f64 across rows: they only pick
            // one of the masks' five signal-to-background levels), the ring = the first and last rows and
            // columns.
            let row_excess = |r: usize| -> f32 {
                let row = &d[r * side..(r + 1) * side];
                let mut acc = [0.0f32; 8];
                let (rc, rt) = row.as_chunks::<8>();
                match w.known[c] {
                    Some(k) => {
                        let (kc, kt) = k[r * side..(r + 1) * side].as_chunks::<8>();
                        for (x, y) in rc.iter().zip(kc) {
                            for l in 0..8 {
                                acc[l] += x[l] - y[l];
                            }
                        }
                        for (x, y) in rt.iter().zip(kt) {
                            acc[0] += x - y;
                        }
                    }
                    None => {
                        for x in rc {
                            for l in 0..8 {
                                acc[l] += x[l];
                            }
                        }
                        for x in rt {
                            acc[0] += x;
                        }
                    }
                }
                acc.iter().sum()
            };
            let excess = |i: usize| f64::from(d[i]) - w.known[c].map_or(0.0, |k| f64::from(k[i]));
            let (mut sum, mut ring) = (0.0f64, 0.0f64);
            for r in 0..side {
                let e = f64::from(row_excess(r));
                sum += e;
                if r == 0 || r + 1 == side {
                    ring += e;
                } else {
                    ring += excess(r * side) + excess(r * side + side - 1);
                }
            }
            let nring = if side > 1 { 4 * side - 4 } else { 1 };
            let b = (ring / nring.max(1) as f64).max(0.0);
            let nc = (sum - b * (side * side) as f64).max(1.0);
            let ((px, py), _) = centres[c];
            let (oy, ox) = self.model.psf[c].origin_px();
            // Window pixel q sits at sample coordinate q + u0 (see `SplinePsf::eval_runs_inline`).
            let du = (w.corner[c].0 as f64 + ox - px).round();
            let dv = (w.corner[c].1 as f64 + oy - py).round();
            let (du, dv) = if du.is_finite() && dv.is_finite() {
                (du as i32, dv as i32)
            } else {
                (0, 0)
            };
            let out = &mut s.runs[c];
            out.clear();
            for &(r, a, b2) in masks.at(c, z, b / nc) {
                let row = r - dv;
                let (a, b2) = ((a - du).max(0), (b2 - du).min(side as i32));
                if row < 0 || row >= side as i32 || a >= b2 {
                    continue;
                }
                out.push(Run {
                    row: row as u32,
                    c0: a as u32,
                    c1: b2 as u32,
                });
            }
            if out.is_empty() {
                full_runs(side, side, out);
            }
        }
    }

    pub(super) fn frac(&self, c: usize) -> f64 {
        if c == 0 {
            self.model.channel_fraction
        } else {
            1.0 - self.model.channel_fraction
        }
    }

    /// Negative log-likelihood up to a constant of the data (the half deviance, see [`half_dev32`]),
    /// gradient and Fisher matrix at `p`; `with_derivs` false computes only the objective; `fresh` says that the model windows already hold the model (and,
    /// with `with_derivs`, its derivatives) at `p`'s position on these pixels. Needs [`Self::prepare`] for
    /// these windows.
    ///
    /// Per channel the sums are taken in the basis of the spline's own derivatives `r = (∂P/∂x_img,
    /// ∂P/∂y_img, ∂P/∂z, P, 1)` — `G = Σ (1 − d'/μ) r`, `S = Σ r rᵀ/μ` — and mapped to the parameters
    /// afterwards by the 5 × 5 matrix `T` of the chain rule (image centre Jacobian, photons, split):
    /// `g = T G`, `H = T S Tᵀ`; the per-pixel work is then 20 multiply–adds on loaded values.
    #[inline(always)]
    pub(super) fn evaluate(
        &self,
        w: &JointWindows,
        p: &[f64; N_PARAMS],
        with_derivs: bool,
        fresh: bool,
        s: &mut MleScratch,
    ) -> Eval {
        let inv_f2 = 1.0 / self.opts.excess_noise;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        let mut ev = Eval {
            at: *p,
            nll: 0.0,
            hd: [0.0; 2],
            g: Vector6::zeros(),
            h: Matrix6::zeros(),
        };
        for c in 0..2 {
            let fc = self.frac(c);
            let (centre, jac) = centres[c];
            let nf = p[3] * fc;
            let b = p[4 + c];
            let n = s.npx[c];
            if !with_derivs {
                if !fresh {
                    self.eval_fit_pixels::<false>(c, w, centre, p[2], s);
                }
                let hd = nll_sum(
                    &s.psf[c].v[..n],
                    [&s.dd[c][..n], &s.add[c][..n]],
                    [&s.dd32[c][..n], &s.add32[c][..n]],
                    nf,
                    b,
                );
                ev.hd[c] = hd;
                ev.nll += hd;
                continue;
            }
            if !fresh {
                self.eval_fit_pixels::<true>(c, w, centre, p[2], s);
            }
            let (dd, add) = (&s.dd[c][..n], &s.add[c][..n]);
            let (nll, gr, sr) =
                fisher_sums(&s.psf[c], [dd, add], [&s.dd32[c], &s.add32[c]], nf, b, n);
            ev.hd[c] = nll;
            ev.nll += nll;
            let t = chain_rule(nf, fc, &jac);
            // S is stored as its upper triangle, row by row.
            let mut sm = [[0.0f64; 5]; 5];
            let mut k = 0;
            for i in 0..5 {
                for j in i..5 {
                    sm[i][j] = sr[k];
                    sm[j][i] = sr[k];
                    k += 1;
                }
            }
            let idx = [0, 1, 2, 3, 4 + c];
            let mut ts = [[0.0f64; 5]; 5];
            for i in 0..5 {
                let mut gi = 0.0;
                for j in 0..5 {
                    gi += t[i][j] * gr[j];
                    let mut v = 0.0;
                    for q in 0..5 {
                        v += t[i][q] * sm[q][j];
                    }
                    ts[i][j] = v;
                }
                ev.g[idx[i]] += gi * inv_f2;
            }
            for i in 0..5 {
                for j in 0..=i {
                    let mut v = 0.0;
                    for q in 0..5 {
                        v += ts[i][q] * t[j][q];
                    }
                    let v = v * inv_f2;
                    ev.h[(idx[i], idx[j])] += v;
                    if i != j {
                        ev.h[(idx[j], idx[i])] += v;
                    }
                }
            }
        }
        ev.nll *= inv_f2;
        ev
    }
}
