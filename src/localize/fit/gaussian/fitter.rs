//! The reusable fitter of one model ([`Fitter`]): checks the window, runs the model's single-precision
//! kernel or the double-precision backend, and the Levenberg–Marquardt iteration with its standard errors.

use super::grid::{planes, FitScratch};
use super::{
    fastmath, linalg, FitError, FitModel, FitOptions, FitResult, FitStatus, LsErrorModel, Objective,
};
use crate::localize::fit::lm::{self, Eval, LmProblem, LmRules, Stopping};
use crate::util::simd;

/// Dot product of two slices whose length is a multiple of 8 (8 partial sums, so it vectorises).
#[inline(always)]
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    for (ca, cb) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for k in 0..8 {
            acc[k] += ca[k] * cb[k];
        }
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// Row `k` of `H = JᵀJ` (entries `l ≥ k`, mirrored) and `g[k] = J_kᵀr`.
///
/// Plain pairwise dot products: fusing several products per pass (sharing the loads of plane `k`) was
/// tried and is slower with SSE2, because LLVM's SLP vectoriser then pairs accumulators of different
/// products and spends more instructions on shuffles than the saved loads.
#[inline(always)]
pub(super) fn hessian_row<const N: usize>(
    jac: &[f64],
    resid: &[f64],
    stride: usize,
    k: usize,
    g: &mut [f64; N],
    h: &mut [[f64; N]; N],
) {
    let jk = &jac[k * stride..(k + 1) * stride];
    g[k] = dot(jk, &resid[..stride]);
    for l in k..N {
        let v = dot(jk, &jac[l * stride..(l + 1) * stride]);
        h[k][l] = v;
        h[l][k] = v;
    }
}

/// Model evaluation and buffers behind the LM iteration ([`lm_loop`]): the double-precision path of any
/// [`FitModel`] ([`F64Backend`]) or a model's single-precision kernel ([`single`]).
pub(crate) trait Backend<const N: usize> {
    /// Model values, residuals and Jacobian at `p` into the backend's buffers; the objective (χ² or
    /// deviance), or `None` if it is not finite (or, for MLE, some `μ ≤ 0`).
    fn evaluate(&mut self, p: &[f64; N]) -> Option<f64>;
    /// `g = J̃ᵀr̃` and `H = J̃ᵀJ̃` of the last [`Backend::evaluate`] into `out` (not `out.obj`); false if
    /// not finite.
    fn normal_equations(&mut self, out: &mut Eval<N>) -> bool;
    /// HC2 sandwich standard errors from the buffers of the last evaluation (which must be at the
    /// result) and `h = JᵀJ` there.
    fn sandwich_std_errors(&mut self, h: &[[f64; N]; N]) -> Option<[f64; N]>;
}

/// The double-precision backend of any [`FitModel`]: Jacobian planes in [`FitScratch`]. `const_term =
/// Σ_{d>0} (d ln d − d)` turns the MLE sum into the deviance.
pub(super) struct F64Backend<'a, M> {
    model: &'a M,
    s: &'a mut FitScratch,
    objective: Objective,
    const_term: f64,
}

impl<M: FitModel<N>, const N: usize> Backend<N> for F64Backend<'_, M> {
    /// Leaves `s.jac` (weighted for MLE) and `s.resid` at `p`.
    #[inline(always)]
    fn evaluate(&mut self, p: &[f64; N]) -> Option<f64> {
        let s = &mut *self.s;
        let n = s.grid.len();
        let stride = s.grid.stride();
        self.model
            .evaluate_window(p, &s.grid, &mut s.values, &mut s.jac);
        for plane in s.jac.chunks_exact_mut(stride) {
            plane[n..].fill(0.0);
        }
        let obj = match self.objective {
            Objective::LeastSquares => {
                for ((r, &mu), &d) in s.resid[..n]
                    .iter_mut()
                    .zip(&s.values[..n])
                    .zip(&s.data[..n])
                {
                    *r = mu - d;
                }
                dot(&s.resid, &s.resid)
            }
            Objective::PoissonMle => {
                // Over the padded length with μ = 1, d = 0 in the padding (corrected below), so the loops
                // have no remainder and vectorise, with the inlined ln.
                s.values[n..].fill(1.0);
                const L: usize = 4;
                let vc = s.values.as_chunks::<L>().0;
                let dc = &s.data.as_chunks::<L>().0[..vc.len()];
                // Separate simple loops: each vectorises on its own, a fused one does not.
                let (mut bad, mut sum_mu) = ([0.0f64; L], [0.0f64; L]);
                for v in vc {
                    for t in 0..L {
                        sum_mu[t] += v[t];
                        bad[t] += if v[t] > 0.0 { 0.0 } else { 1.0 };
                    }
                }
                if bad.iter().sum::<f64>() > 0.0 {
                    return None;
                }
                let mut sum_dlnmu = [0.0f64; L];
                for (v, d) in vc.iter().zip(dc) {
                    for t in 0..L {
                        sum_dlnmu[t] += d[t] * fastmath::ln(v[t]);
                    }
                }
                for (((w, r), &mu), &d) in s
                    .weight
                    .iter_mut()
                    .zip(s.resid.iter_mut())
                    .zip(&s.values)
                    .zip(&s.data)
                {
                    let wi = 1.0 / mu.sqrt();
                    *w = wi;
                    *r = (mu - d) * wi;
                }
                s.resid[n..].fill(0.0);
                for plane in s.jac.chunks_exact_mut(stride) {
                    for (j, &w) in plane.iter_mut().zip(&s.weight) {
                        *j *= w;
                    }
                }
                let sum_mu: f64 = sum_mu.iter().sum::<f64>() - (stride - n) as f64;
                2.0 * (sum_mu - sum_dlnmu.iter().sum::<f64>() + self.const_term)
            }
        };
        obj.is_finite().then_some(obj)
    }

    #[inline(always)]
    fn normal_equations(&mut self, out: &mut Eval<N>) -> bool {
        let stride = self.s.grid.stride();
        for k in 0..N {
            hessian_row(
                &self.s.jac,
                &self.s.resid,
                stride,
                k,
                &mut out.g,
                &mut out.h,
            );
        }
        out.g.iter().all(|v| v.is_finite()) && out.h.iter().flatten().all(|v| v.is_finite())
    }

    #[inline(always)]
    fn sandwich_std_errors(&mut self, h: &[[f64; N]; N]) -> Option<[f64; N]> {
        sandwich_std_errors(self.s, h)
    }
}

/// Sandwich (HC2) standard errors of a least-squares fit from the scratch buffers at the result: `h` is
/// `JᵀJ`, `s.jac` holds `J`, `s.resid` holds `r` (both zero past the window). Overwrites `s.aux`.
///
/// `se_k² = Σᵢ wᵢ tₖᵢ²` with the influence `tᵢ = (JᵀJ)⁻¹Jᵢ`, leverage `hᵢ = Jᵢᵀtᵢ` and
/// `wᵢ = rᵢ²/(1 − hᵢ)`, i.e. the diagonal of `(JᵀJ)⁻¹ (Σ wᵢ JᵢJᵢᵀ) (JᵀJ)⁻¹`. One pass over the pixels writes
/// `wᵢ tₖᵢ²` into `N` planes (a loop without reductions, which the compiler vectorises across pixels),
/// then `N` plane sums.
#[inline(always)]
pub(super) fn sandwich_std_errors<const N: usize>(
    s: &mut FitScratch,
    h: &[[f64; N]; N],
) -> Option<[f64; N]> {
    let n = s.grid.len();
    let stride = s.grid.stride();
    let inv = linalg::inverse(h)?;
    let jac = &s.jac[..N * stride];
    let js: [&[f64]; N] = std::array::from_fn(|k| &jac[k * stride..k * stride + n]);
    let resid = &s.resid[..n];
    let mut outs = planes::<_, N>(&mut s.aux, stride, n);
    // Explicit loops: `array::from_fn` closures are not always inlined here, which made this loop
    // scalar function calls (measured 2× slower).
    for i in 0..n {
        let mut j = [0.0; N];
        for k in 0..N {
            j[k] = js[k][i];
        }
        let mut t = [0.0; N];
        let mut lev = 0.0;
        for k in 0..N {
            let mut v = 0.0;
            for m in 0..N {
                v += inv[k][m] * j[m];
            }
            t[k] = v;
            lev += j[k] * v;
        }
        let w = resid[i] * resid[i] / (1.0 - lev).max(1e-9);
        for k in 0..N {
            outs[k][i] = w * t[k] * t[k];
        }
    }
    let mut se = [0.0; N];
    for (e, out) in se.iter_mut().zip(outs.iter_mut()) {
        let mut acc = [0.0f64; 4];
        let chunks = out.as_chunks::<4>();
        for c in chunks.0 {
            for t in 0..4 {
                acc[t] += c[t];
            }
        }
        let tail: f64 = chunks.1.iter().sum();
        *e = ((acc[0] + acc[2]) + (acc[1] + acc[3]) + tail).sqrt();
    }
    Some(se)
}

/// Bounds of the Marquardt damping λ (keep it from underflowing to 0 or overflowing in long runs).
pub(super) const LAMBDA_MIN: f64 = 1e-15;
/// See [`LAMBDA_MIN`].
pub(super) const LAMBDA_MAX: f64 = 1e15;

/// Largest damping λ at which a step's predicted objective decrease is trusted to declare convergence
/// without evaluating the step (the damped step is then within ~1 % of the Gauss–Newton step).
pub(super) const PREDICT_LAMBDA_MAX: f64 = 1e-2;

/// Margin (px) by which the fitted position may lie outside the window before the fit is
/// [`FitStatus::OutOfWindow`].
pub const OUT_OF_WINDOW_MARGIN_PX: f64 = 1.0;

/// True if `(x, y)` lies more than `margin` px outside a `width × height` window (or is NaN).
#[inline]
pub(super) fn outside(pos: (f64, f64), width: usize, height: usize, margin: f64) -> bool {
    let (x, y) = pos;
    !(x >= -margin && x <= width as f64 + margin && y >= -margin && y <= height as f64 + margin)
}

/// A reusable Levenberg–Marquardt fitter for one model: owns the model, the options and the scratch
/// buffers, so repeated [`Fitter::fit`] calls on equally sized windows allocate nothing.
#[derive(Debug, Clone)]
pub struct Fitter<M: FitModel<N>, const N: usize> {
    pub(super) model: M,
    pub(super) opts: FitOptions,
    pub(super) scratch: FitScratch,
}

impl<M: FitModel<N>, const N: usize> Fitter<M, N> {
    /// A fitter for `model` with options `opts`.
    ///
    /// # Errors
    /// [`FitError::InvalidOptions`] if `opts` fails [`FitOptions::validate`].
    pub fn new(model: M, opts: FitOptions) -> Result<Self, FitError> {
        opts.validate()?;
        Ok(Self {
            model,
            opts,
            scratch: FitScratch::new(),
        })
    }

    /// The model being fitted.
    pub fn model(&self) -> &M {
        &self.model
    }

    /// The iteration options.
    pub fn options(&self) -> &FitOptions {
        &self.opts
    }

    /// Fit one window (`width × height` px, row-major, rows = y) starting from `init` (parameters in the
    /// model's order) or, if `None`, from [`FitModel::initial_guess`]. Never panics: a wrong window length,
    /// an empty window, fewer pixels than parameters, a non-finite pixel or initial guess give
    /// [`FitStatus::InvalidInput`]; a position more than [`OUT_OF_WINDOW_MARGIN_PX`] outside the window
    /// gives [`FitStatus::OutOfWindow`].
    pub fn fit(
        &mut self,
        window: &[f32],
        width: usize,
        height: usize,
        init: Option<&[f64; N]>,
    ) -> FitResult<N> {
        simd::dispatch(
            #[inline(always)]
            || self.fit_impl(window, width, height, init),
        )
    }

    /// The body of [`Fitter::fit`], inlined into each instruction-set instance ([`simd::dispatch`]: the model
    /// kernels, the `JᵀJ` dot products, the standard errors and the small linear solves are vectorised for
    /// AVX2 there).
    #[inline(always)]
    pub(crate) fn fit_impl(
        &mut self,
        window: &[f32],
        width: usize,
        height: usize,
        init: Option<&[f64; N]>,
    ) -> FitResult<N> {
        let n = match width.checked_mul(height) {
            Some(n) if n > N && window.len() == n => n,
            _ => return FitResult::invalid(),
        };
        if !window.iter().all(|v| v.is_finite()) {
            return FitResult::invalid();
        }
        if let Some(r) = self.model.fit_single_precision(
            &self.opts,
            &mut self.scratch.single,
            window,
            width,
            height,
            init,
        ) {
            return r;
        }
        let objective = self.opts.objective;
        let model = &self.model;
        let s = &mut self.scratch;
        s.prepare(width, height, N);

        let mut const_term = 0.0;
        match objective {
            Objective::LeastSquares => {
                for (d, &v) in s.data[..n].iter_mut().zip(window) {
                    *d = f64::from(v);
                }
            }
            Objective::PoissonMle => {
                for (d, &v) in s.data[..n].iter_mut().zip(window) {
                    let c = f64::from(v).max(0.0);
                    *d = c;
                    if c > 0.0 {
                        const_term += c * fastmath::ln(c) - c;
                    }
                }
            }
        }
        let guess = || model.initial_guess(window, width, height);
        let Some(p) = start_point(model, init, guess, width, height, objective) else {
            return FitResult::invalid();
        };
        let mut backend = F64Backend {
            model,
            s,
            objective,
            const_term,
        };
        lm_loop(model, &self.opts, &mut backend, p, width, height, n)
    }
}

/// The constrained starting point of a fit: `init` or `guess()`; `None` if not finite.
#[inline(always)]
pub(crate) fn start_point<M: FitModel<N>, const N: usize>(
    model: &M,
    init: Option<&[f64; N]>,
    guess: impl FnOnce() -> [f64; N],
    width: usize,
    height: usize,
    objective: Objective,
) -> Option<[f64; N]> {
    let mut p = match init {
        Some(p0) => *p0,
        None => guess(),
    };
    if !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    model.constrain(&mut p, width, height, objective);
    Some(p)
}

/// The Gaussian fit as a problem of the shared Levenberg–Marquardt loop: a backend's model evaluation and
/// normal equations, the model's constraint, the hand-written Cholesky of `util::linalg`, and the runaway
/// test of the position.
struct GaussianProblem<'a, M, B> {
    model: &'a M,
    backend: &'a mut B,
    width: usize,
    height: usize,
    objective: Objective,
    /// A position this far outside the window (px) ends the fit as [`FitStatus::OutOfWindow`].
    runaway: f64,
}

impl<M: FitModel<N>, B: Backend<N>, const N: usize> LmProblem<N> for GaussianProblem<'_, M, B> {
    #[inline(always)]
    fn objective(&mut self, p: &[f64; N]) -> Option<f64> {
        self.backend.evaluate(p)
    }

    #[inline(always)]
    fn derivatives(&mut self, out: &mut Eval<N>) -> bool {
        self.backend.normal_equations(out)
    }

    #[inline(always)]
    fn constrain(&self, p: &mut [f64; N]) {
        self.model
            .constrain(p, self.width, self.height, self.objective);
    }

    #[inline(always)]
    fn damped_step(&mut self, at: &Eval<N>, lambda: f64) -> Option<[f64; N]> {
        let mut chol = [[0.0; N]; N];
        if !linalg::cholesky_damped(&at.h, lambda, &mut chol) {
            return None;
        }
        Some(linalg::cholesky_solve(&chol, &at.g.map(|v| -v)))
    }

    #[inline(always)]
    fn stop_at(&self, p: &[f64; N]) -> Option<FitStatus> {
        outside(
            self.model.position(p),
            self.width,
            self.height,
            self.runaway,
        )
        .then_some(FitStatus::OutOfWindow)
    }
}

/// The Levenberg–Marquardt fit (module docs) from the constrained start `p` on a `width × height` window
/// of `n` pixels whose data the backend holds, by the shared loop ([`lm::minimize`] with the relative
/// rules); standard errors and status as documented on [`Fitter::fit`]. `g` and `H` are computed only at
/// accepted points.
#[inline(always)]
pub(crate) fn lm_loop<M: FitModel<N>, B: Backend<N>, const N: usize>(
    model: &M,
    opts: &FitOptions,
    backend: &mut B,
    p: [f64; N],
    width: usize,
    height: usize,
    n: usize,
) -> FitResult<N> {
    let objective = opts.objective;
    let mut e0 = Eval::<N>::ZERO;
    match backend.evaluate(&p) {
        Some(obj) => e0.obj = obj,
        None => return FitResult::invalid(),
    }
    if !backend.normal_equations(&mut e0) {
        return FitResult::invalid();
    }
    let rules = LmRules {
        max_iterations: opts.max_iterations,
        lambda_init: opts.lambda_init,
        stopping: Stopping::Relative {
            tolerance: opts.tolerance,
            predict_lambda_max: PREDICT_LAMBDA_MAX,
            lambda_bounds: (LAMBDA_MIN, LAMBDA_MAX),
        },
    };
    let mut problem = GaussianProblem {
        model,
        backend: &mut *backend,
        width,
        height,
        objective,
        runaway: width.max(height) as f64,
    };
    let out = lm::minimize(&mut problem, &rules, p, e0);
    let (p, mut status) = (out.p, out.status);
    let mut std_errors = [f64::NAN; N];
    if matches!(status, FitStatus::Converged | FitStatus::MaxIterations) {
        let h = &out.eval.h;
        let errors = match (objective, opts.ls_errors) {
            (Objective::PoissonMle, _) => linalg::inverse_diagonal(h).map(|d| d.map(f64::sqrt)),
            (Objective::LeastSquares, LsErrorModel::Homoscedastic) => {
                let var = out.eval.obj / (n - N) as f64;
                linalg::inverse_diagonal(h).map(|d| d.map(|v| (v * var).sqrt()))
            }
            (Objective::LeastSquares, LsErrorModel::Sandwich) => {
                // The buffers may hold the last (rejected) trial: re-evaluate at the result (it was
                // evaluated before, so this succeeds).
                if out.buffers_at || backend.evaluate(&p).is_some() {
                    backend.sandwich_std_errors(h)
                } else {
                    None
                }
            }
        };
        match errors {
            Some(e) => std_errors = e,
            None => status = FitStatus::Singular,
        }
    }
    if outside(model.position(&p), width, height, OUT_OF_WINDOW_MARGIN_PX) {
        status = FitStatus::OutOfWindow;
    }
    FitResult {
        params: p,
        std_errors,
        status,
        chi2: out.eval.obj,
        iterations: out.iterations,
    }
}
