//! The iteration: Levenberg–Marquardt with the Fisher information as the Hessian from the linear start,
//! the parameters held at their bounds, and the coarse z search when the fit from the start fails.

use nalgebra::{Matrix6, Vector6};

use super::model::Eval;
use super::{ChannelGeometry, JointFitter, JointWindows, MleFit, MleScratch, N_PARAMS};
use crate::localize::fit::lm::{self, LmProblem, LmRules, Stopping};
use crate::localize::fit::FitStatus;
use crate::profile::spline::full_runs;

impl<G: ChannelGeometry> JointFitter<G> {
    /// The Fisher matrix and gradient of `ev` (at `p`) for a step of the parameters that are free: a
    /// parameter at a bound of [`Self::constrain`] whose gradient pushes it further out is held there
    /// (its row and column replaced by the identity's, its gradient by 0, so its step is 0), as in a
    /// projected Newton method. Without this, the step of an emitter on background-free data asks for a
    /// negative background, the clamp spoils the other parameters' part of it, and the fit zigzags for
    /// tens of iterations (9 on average at background 0) instead of converging in a few. For KKT points
    /// (held parameters have no further descent) the Newton decrement of the rest is the convergence test.
    #[inline(always)]
    pub(super) fn free_system(
        &self,
        p: &[f64; N_PARAMS],
        ev: &Eval,
    ) -> (Matrix6<f64>, Vector6<f64>) {
        let held = self.held(p, ev);
        let (mut h, mut g) = (ev.h, ev.g);
        for k in 0..N_PARAMS {
            if held[k] {
                for j in 0..N_PARAMS {
                    h[(k, j)] = 0.0;
                    h[(j, k)] = 0.0;
                }
                h[(k, k)] = 1.0;
                g[k] = 0.0;
            }
        }
        (h, g)
    }

    /// The parameters at a bound of [`Self::constrain`] whose gradient in `ev` pushes them further out.
    #[inline(always)]
    pub(super) fn held(&self, p: &[f64; N_PARAMS], ev: &Eval) -> [bool; N_PARAMS] {
        let (lo, hi) = self.z_range();
        let g = &ev.g;
        [
            false,
            false,
            (p[2] <= lo && g[2] > 0.0) || (p[2] >= hi && g[2] < 0.0),
            p[3] <= 1.0 && g[3] > 0.0,
            p[4] <= 1e-6 && g[4] > 0.0,
            p[5] <= 1e-6 && g[5] > 0.0,
        ]
    }

    pub(super) fn constrain(&self, p: &mut [f64; N_PARAMS]) {
        let (lo, hi) = self.z_range();
        p[2] = p[2].clamp(lo, hi);
        p[3] = p[3].max(1.0);
        p[4] = p[4].max(1e-6);
        p[5] = p[5].max(1e-6);
    }

    /// Depth range the model covers (nm).
    pub fn z_range(&self) -> (f64, f64) {
        let (a0, a1) = self.model.psf[0].z_range_nm();
        let (b0, b1) = self.model.psf[1].z_range_nm();
        (a0.max(b0), a1.min(b1))
    }

    /// LM from `p` (photons and backgrounds already set) by the shared loop ([`lm::minimize`] with the
    /// Newton-decrement rules); `fresh`: the model windows hold the model and its derivatives at `p`'s
    /// position (from [`Self::linear_init`]).
    #[inline(always)]
    pub(super) fn lm(
        &self,
        w: &JointWindows,
        p: [f64; N_PARAMS],
        fresh: bool,
        s: &mut MleScratch,
    ) -> (MleFit, Eval) {
        let start = Eval::zero(p);
        let mut problem = JointProblem {
            f: self,
            w,
            s,
            fresh,
            last: start,
            cur: start,
            free: (Matrix6::zeros(), Vector6::zeros()),
        };
        // The start's objective as it is (the loop compares the steps' with it, finite or not).
        let _ = problem.objective(&p);
        let mut e0 = lm::Eval::ZERO;
        e0.obj = problem.last.nll;
        problem.derivatives(&mut e0);
        let rules = LmRules {
            max_iterations: self.opts.max_iterations,
            lambda_init: self.opts.lambda_init,
            stopping: Stopping::NewtonDecrement {
                tolerance: self.opts.tolerance,
                final_step: self.opts.final_step,
                lambda_min: 1e-9,
                lambda_max: 1e10,
            },
        };
        let out = lm::minimize(&mut problem, &rules, p, e0);
        problem.s.psf_at_fit = out.buffers_at;
        let fit = MleFit {
            params: out.p,
            crlb: [f64::NAN; N_PARAMS],
            status: out.status,
            iterations: out.iterations,
            log_likelihood: f64::NAN,
            deviance: f64::NAN,
            gof_z: f64::NAN,
            shape_z: f64::NAN,
            gof_flag: false,
            searched: false,
            llr: f64::NAN,
        };
        (fit, problem.cur)
    }

    /// Fit from a start `(x px, y px, z nm)` (photons and backgrounds are solved linearly there); falls
    /// back to a coarse z search when that fit does not converge or ends at the end of the z range.
    pub fn fit(&self, w: &JointWindows, start: (f64, f64, f64), s: &mut MleScratch) -> MleFit {
        crate::util::simd::dispatch(
            #[inline(always)]
            || self.fit_impl(w, start, s),
        )
    }

    /// The body of [`Self::fit`], inlined into each instruction-set instance (`util::simd::dispatch`: the
    /// spline evaluation, the Fisher sums and the deviance are compiled for AVX2 there).
    #[inline(always)]
    pub(crate) fn fit_impl(
        &self,
        w: &JointWindows,
        start: (f64, f64, f64),
        s: &mut MleScratch,
    ) -> MleFit {
        let n = w.side * w.side;
        if w.data[0].len() != n || w.data[1].len() != n {
            return self.failed(start, FitStatus::InvalidInput);
        }
        for c in 0..2 {
            if w.var_map[c].is_some_and(|m| m.len() != n)
                || w.known[c].is_some_and(|m| m.len() != n)
            {
                return self.failed(start, FitStatus::InvalidInput);
            }
        }
        if !(start.0.is_finite() && start.1.is_finite() && start.2.is_finite()) {
            return self.failed(start, FitStatus::InvalidInput);
        }
        let (zlo, zhi) = self.z_range();
        let z0 = start.2.clamp(zlo, zhi);
        self.select_mask(w, start.0, start.1, z0, s);
        self.prepare(w, s);
        let nb = self.linear_init::<true>(w, start.0, start.1, z0, s);
        let p0 = [start.0, start.1, z0, nb[0], nb[1], nb[2]];
        let (mut best, mut best_ev) = self.lm(w, p0, true, s);
        let masked = self.masks.is_some();
        let at_edge = |f: &MleFit| {
            let m = 0.25 * self.model.psf[0].dz_nm();
            f.params[2] <= zlo + m || f.params[2] >= zhi - m
        };
        if (best.status != FitStatus::Converged || at_edge(&best)) && self.opts.coarse_z_steps >= 2
        {
            // Keep the channel-1 image where the start put it; scan z (on the whole windows: the masks
            // differ between depths).
            if masked {
                for c in 0..2 {
                    full_runs(w.side, w.side, &mut s.runs[c]);
                }
                self.prepare(w, s);
            }
            let (p1, _) = self.geometry.centres(start.0, start.1, z0)[0];
            let k = self.opts.coarse_z_steps;
            let mut top: Option<(f64, [f64; N_PARAMS])> = None;
            for i in 0..k {
                let z = zlo + (zhi - zlo) * i as f64 / (k - 1) as f64;
                let (q1, _) = self.geometry.centres(start.0, start.1, z)[0];
                let (x, y) = (start.0 + p1.0 - q1.0, start.1 + p1.1 - q1.1);
                let nb = self.linear_init::<false>(w, x, y, z, s);
                let p = [x, y, z, nb[0], nb[1], nb[2]];
                let e = self.evaluate(w, &p, false, false, s).nll;
                if e.is_finite() && top.is_none_or(|t| e < t.0) {
                    top = Some((e, p));
                }
            }
            if let Some((_, p)) = top {
                // Likelihoods of both candidates on the same pixels: the whole windows when masked.
                let (e_first, f, e) = if masked {
                    let e_first = self.evaluate(w, &best.params, false, false, s).nll;
                    self.select_mask(w, p[0], p[1], p[2], s);
                    self.prepare(w, s);
                    let (f, e) = self.lm(w, p, false, s);
                    for c in 0..2 {
                        full_runs(w.side, w.side, &mut s.runs[c]);
                    }
                    self.prepare(w, s);
                    let mut e_all = self.evaluate(w, &f.params, false, false, s);
                    e_all.g = e.g;
                    e_all.h = e.h;
                    (e_first, f, e_all)
                } else {
                    let (f, e) = self.lm(w, p, false, s);
                    (best_ev.nll, f, e)
                };
                let better = match (f.status, best.status) {
                    (FitStatus::Converged, FitStatus::Converged) => e.nll < e_first,
                    (FitStatus::Converged, _) => true,
                    (_, FitStatus::Converged) => false,
                    _ => e.nll < e_first,
                };
                if masked {
                    // Back to the pixels of the chosen fit for its statistics.
                    let q = if better { p } else { p0 };
                    self.select_mask(w, q[0], q[1], q[2], s);
                    self.prepare(w, s);
                }
                if better {
                    best = f;
                    best_ev = e;
                }
                best.searched = true;
            }
            // The search overwrote the model windows (and may have changed the pixels).
            s.psf_at_fit = false;
        }
        self.finish(w, best, &best_ev, s)
    }

    pub(super) fn failed(&self, start: (f64, f64, f64), status: FitStatus) -> MleFit {
        MleFit {
            params: [start.0, start.1, start.2, f64::NAN, f64::NAN, f64::NAN],
            crlb: [f64::NAN; N_PARAMS],
            status,
            iterations: 0,
            log_likelihood: f64::NAN,
            deviance: f64::NAN,
            gof_z: f64::NAN,
            shape_z: f64::NAN,
            gof_flag: false,
            searched: false,
            llr: f64::NAN,
        }
    }
}

/// The joint fit as a problem of the shared Levenberg–Marquardt loop: the objective with its gradient and
/// Fisher matrix ([`JointFitter::evaluate`], always with derivatives), the parameters held at their bounds
/// ([`JointFitter::free_system`], whose system both the Newton decrement and the damped step solve, with
/// nalgebra's Cholesky), the constraint, and the trust limits of a step (1 px laterally, 250 nm in z).
struct JointProblem<'a, 'w, G: ChannelGeometry> {
    f: &'a JointFitter<G>,
    w: &'a JointWindows<'w>,
    s: &'a mut MleScratch,
    /// The model windows hold the model and its derivatives at the first evaluation's position.
    fresh: bool,
    /// The last evaluation.
    last: Eval,
    /// The evaluation at the current point, and its system of the free parameters.
    cur: Eval,
    free: (Matrix6<f64>, Vector6<f64>),
}

impl<G: ChannelGeometry> LmProblem<N_PARAMS> for JointProblem<'_, '_, G> {
    #[inline(always)]
    fn objective(&mut self, p: &[f64; N_PARAMS]) -> Option<f64> {
        let fresh = std::mem::replace(&mut self.fresh, false);
        self.last = self.f.evaluate(self.w, p, true, fresh, self.s);
        self.last.nll.is_finite().then_some(self.last.nll)
    }

    #[inline(always)]
    fn derivatives(&mut self, out: &mut lm::Eval<N_PARAMS>) -> bool {
        for i in 0..N_PARAMS {
            out.g[i] = self.last.g[i];
            for j in 0..N_PARAMS {
                out.h[i][j] = self.last.h[(i, j)];
            }
        }
        true
    }

    #[inline(always)]
    fn constrain(&self, p: &mut [f64; N_PARAMS]) {
        self.f.constrain(p);
    }

    #[inline(always)]
    fn new_point(&mut self, p: &[f64; N_PARAMS], _at: &lm::Eval<N_PARAMS>) {
        self.cur = self.last;
        self.free = self.f.free_system(p, &self.cur);
    }

    /// The Newton step of the free system and its decrement `gᵀH⁻¹g`: twice the decrease of −ln L that the
    /// quadratic model predicts for the step, and the squared Fisher-metric distance to its optimum.
    #[inline(always)]
    fn newton_step(&mut self, _at: &lm::Eval<N_PARAMS>) -> Option<([f64; N_PARAMS], f64)> {
        let (h, g) = &self.free;
        let ch = h.cholesky()?;
        let step = ch.solve(&(-g));
        let nd = -g.dot(&step);
        Some((step.into(), nd))
    }

    #[inline(always)]
    fn damped_step(&mut self, _at: &lm::Eval<N_PARAMS>, lambda: f64) -> Option<[f64; N_PARAMS]> {
        let (mut a, g) = self.free;
        for k in 0..N_PARAMS {
            a[(k, k)] *= 1.0 + lambda;
        }
        let ch = a.cholesky()?;
        Some(ch.solve(&(-g)).into())
    }

    #[inline(always)]
    fn limit_step(&self, d: &mut [f64; N_PARAMS]) {
        let lat = d[0].abs().max(d[1].abs());
        if lat > 1.0 {
            d[0] /= lat;
            d[1] /= lat;
        }
        d[2] = d[2].clamp(-250.0, 250.0);
    }

    #[inline(always)]
    fn step_is_small(&self, d: &[f64; N_PARAMS]) -> bool {
        d[0].abs() < 1e-5 && d[1].abs() < 1e-5 && d[2].abs() < 1e-3
    }
}
