//! The one Levenberg–Marquardt loop of the fitters, over a problem trait ([`LmProblem`]): the problem
//! evaluates the objective, its gradient `g` and curvature `H` (Gauss–Newton `JᵀJ` or the Fisher matrix),
//! solves the damped system `(H + λ·diag H) δ = −g`, constrains the parameters and limits the steps; the
//! loop owns the damping, the acceptance of steps and the stopping rules ([`Stopping`]: the Gaussian
//! fitter's relative-change rules or the spline MLE's Newton-decrement rules, each fitter's arithmetic
//! exactly). The linear solves stay with the problems: the Gaussian fitter's hand-written Cholesky and the
//! spline MLE's nalgebra one (on its free parameters) round differently, and each keeps its own numbers.
//!
//! Everything is `#[inline(always)]`: the loop is inlined into each fitter's fit, and so into its AVX2
//! instance (`util::simd::dispatch`).

use super::FitStatus;

/// Objective, gradient and curvature at one parameter vector.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Eval<const N: usize> {
    /// The objective (χ², deviance or negative log-likelihood up to a constant).
    pub(crate) obj: f64,
    /// Gradient (the problem's scaling, e.g. `J̃ᵀr̃`, half the gradient of χ²).
    pub(crate) g: [f64; N],
    /// Curvature matrix (`J̃ᵀJ̃` or the Fisher information).
    pub(crate) h: [[f64; N]; N],
}

impl<const N: usize> Eval<N> {
    /// All zeros.
    pub(crate) const ZERO: Self = Self {
        obj: 0.0,
        g: [0.0; N],
        h: [[0.0; N]; N],
    };
}

/// A least-squares or likelihood problem the loop minimises.
pub(crate) trait LmProblem<const N: usize> {
    /// The objective at `p` (its model values left in the problem's buffers); `None` when it is not finite
    /// (or undefined, e.g. a non-positive Poisson mean).
    fn objective(&mut self, p: &[f64; N]) -> Option<f64>;
    /// Gradient and curvature of the last [`Self::objective`] into `out.g`, `out.h` (not `out.obj`); false
    /// when they are not finite.
    fn derivatives(&mut self, out: &mut Eval<N>) -> bool;
    /// Project `p` onto the feasible set in place (non-finite values stay non-finite).
    fn constrain(&self, p: &mut [f64; N]);
    /// The step `δ` of `(H + λ·diag H) δ = −g` at `at`, `None` when that matrix is not positive definite.
    fn damped_step(&mut self, at: &Eval<N>, lambda: f64) -> Option<[f64; N]>;
    /// `at` (at parameters `p`) is the current point: the start, or an accepted step.
    #[inline(always)]
    fn new_point(&mut self, p: &[f64; N], at: &Eval<N>) {
        let _ = (p, at);
    }
    /// The full Newton step at the current point and its Newton decrement `−gᵀδ` ([`Stopping::NewtonDecrement`]);
    /// `None` when the curvature cannot be factorised.
    #[inline(always)]
    fn newton_step(&mut self, at: &Eval<N>) -> Option<([f64; N], f64)> {
        let _ = at;
        None
    }
    /// Limit a step in place (trust region).
    #[inline(always)]
    fn limit_step(&self, d: &mut [f64; N]) {
        let _ = d;
    }
    /// Whether a rejected (limited) step is small enough to call a flat objective converged
    /// ([`Stopping::NewtonDecrement`]).
    #[inline(always)]
    fn step_is_small(&self, d: &[f64; N]) -> bool {
        let _ = d;
        true
    }
    /// A status that ends the fit at the accepted point `p` (e.g. the position ran out of the window).
    #[inline(always)]
    fn stop_at(&self, p: &[f64; N]) -> Option<FitStatus> {
        let _ = p;
        None
    }
}

/// When the loop stops, and how the damping moves.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Stopping {
    /// The Gaussian fitter's rules (relative, `tolerance` dimensionless): converged when a step is negligible
    /// in every parameter (`|δₖ| ≤ tol·(|pₖ| + tol)`), when at `λ ≤ predict_lambda_max` the quadratic model
    /// predicts a decrease `−(2gᵀδ + δᵀHδ) ≤ tol·obj` (the step is then not evaluated), or when an accepted
    /// step decreased (a rejected one increased) the objective by at most `tol` of it. λ ÷ 10 / × 10 within
    /// `lambda_bounds`; a damped system that cannot be factorised is [`FitStatus::Singular`], and so is a
    /// non-finite trial.
    Relative {
        /// Relative tolerance.
        tolerance: f64,
        /// Largest λ at which the predicted decrease is trusted.
        predict_lambda_max: f64,
        /// Bounds of λ.
        lambda_bounds: (f64, f64),
    },
    /// The spline MLE's rules (absolute, log-likelihood units): converged when the Newton decrement `gᵀH⁻¹g/2`
    /// at a new point is below `tolerance`; below `final_step` the fit ends with the full Newton step without
    /// evaluating it; converged when an accepted step decreased the objective by less than `tolerance`, or a
    /// rejected small step ([`LmProblem::step_is_small`]) increased it by less. λ ÷ 10 down to `lambda_min` on
    /// an accepted step, × 10 otherwise (also when the damped system cannot be factorised), and
    /// [`FitStatus::Singular`] beyond `lambda_max`; a non-finite trial is [`FitStatus::InvalidInput`].
    NewtonDecrement {
        /// Absolute tolerance.
        tolerance: f64,
        /// Newton decrement below which the last step is taken unevaluated.
        final_step: f64,
        /// Floor of λ.
        lambda_min: f64,
        /// λ beyond which the fit is singular.
        lambda_max: f64,
    },
}

/// The loop's options.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LmRules {
    /// Iteration limit (linear solves).
    pub(crate) max_iterations: u32,
    /// Initial Marquardt λ.
    pub(crate) lambda_init: f64,
    /// Stopping and damping rules.
    pub(crate) stopping: Stopping,
}

/// The end of a minimisation.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LmOutcome<const N: usize> {
    /// The result.
    pub(crate) p: [f64; N],
    /// Objective, gradient and curvature at the last accepted point (`p`, unless the fit ended with an
    /// unevaluated Newton step).
    pub(crate) eval: Eval<N>,
    /// How it ended ([`FitStatus::MaxIterations`] at the iteration limit).
    pub(crate) status: FitStatus,
    /// Linear solves (damped steps tried).
    pub(crate) iterations: u32,
    /// Whether the problem's buffers hold the evaluation of `eval` (the last evaluation was accepted).
    pub(crate) buffers_at: bool,
}

/// Minimise from `p0`, whose evaluation `e0` the caller made (the problem's buffers hold it).
#[inline(always)]
pub(crate) fn minimize<P: LmProblem<N>, const N: usize>(
    problem: &mut P,
    rules: &LmRules,
    p0: [f64; N],
    e0: Eval<N>,
) -> LmOutcome<N> {
    // Two evaluation slots: `evals[cur]` is at `p`, the other receives trials (no copies).
    let mut evals = [e0, Eval::<N>::ZERO];
    let mut cur = 0;
    let mut p = p0;
    problem.new_point(&p, &evals[0]);
    let mut buffers_at = true;
    let mut lambda = rules.lambda_init;
    let mut status = FitStatus::MaxIterations;
    let mut iterations = 0;
    // Whether `p` changed since its Newton decrement was tested.
    let mut new_point = true;
    while iterations < rules.max_iterations {
        if let Stopping::NewtonDecrement {
            tolerance,
            final_step,
            ..
        } = rules.stopping
        {
            if new_point {
                new_point = false;
                // The decrease of the objective that the quadratic model predicts for a full Newton step:
                // below the tolerance a further step would not be worth evaluating; below `final_step` the
                // quadratic model is accurate enough to take that step unevaluated.
                if let Some((step, nd)) = problem.newton_step(&evals[cur]) {
                    if nd.is_finite() && 0.5 * nd < tolerance {
                        status = FitStatus::Converged;
                        break;
                    }
                    if nd.is_finite() && 0.5 * nd < final_step {
                        let mut q = p;
                        for k in 0..N {
                            q[k] += step[k];
                        }
                        problem.constrain(&mut q);
                        if q.iter().all(|v| v.is_finite()) {
                            p = q;
                            status = FitStatus::Converged;
                            break;
                        }
                    }
                }
            }
        }
        iterations += 1;
        let (lo, hi) = evals.split_at_mut(1);
        let (at_p, trial_eval) = if cur == 0 {
            (&lo[0], &mut hi[0])
        } else {
            (&hi[0], &mut lo[0])
        };
        let Some(mut d) = problem.damped_step(at_p, lambda) else {
            match rules.stopping {
                Stopping::Relative { .. } => {
                    status = FitStatus::Singular;
                    break;
                }
                Stopping::NewtonDecrement { lambda_max, .. } => {
                    lambda *= 10.0;
                    if lambda > lambda_max {
                        status = FitStatus::Singular;
                        break;
                    }
                    continue;
                }
            }
        };
        problem.limit_step(&mut d);
        let mut trial = p;
        for (t, dk) in trial.iter_mut().zip(&d) {
            *t += dk;
        }
        problem.constrain(&mut trial);
        if !trial.iter().all(|v| v.is_finite()) {
            status = match rules.stopping {
                Stopping::Relative { .. } => FitStatus::Singular,
                Stopping::NewtonDecrement { .. } => FitStatus::InvalidInput,
            };
            break;
        }
        if let Stopping::Relative {
            tolerance: tol,
            predict_lambda_max,
            ..
        } = rules.stopping
        {
            let step: [f64; N] = std::array::from_fn(|k| trial[k] - p[k]);
            if step
                .iter()
                .zip(&p)
                .all(|(d, q)| d.abs() <= tol * (q.abs() + tol))
            {
                // Negligible step: p is the minimum to within the tolerance.
                status = FitStatus::Converged;
                break;
            }
            if lambda <= predict_lambda_max {
                // Decrease predicted by the quadratic model, obj(p + d) ≈ obj + 2gᵀd + dᵀHd (LS: χ² with
                // g = Jᵀr, H = JᵀJ; MLE: the deviance's Fisher-scoring model). Below the tolerance, the
                // step is not worth evaluating.
                let mut pred = 0.0;
                for k in 0..N {
                    let hd: f64 = (0..N).map(|l| at_p.h[k][l] * step[l]).sum();
                    pred -= step[k] * (2.0 * at_p.g[k] + hd);
                }
                if pred >= 0.0 && pred <= tol * at_p.obj {
                    status = FitStatus::Converged;
                    break;
                }
            }
        }
        let trial_obj = problem.objective(&trial);
        buffers_at = false;
        let accepted = match trial_obj {
            Some(obj) if obj <= at_p.obj => {
                trial_eval.obj = obj;
                problem.derivatives(trial_eval)
            }
            _ => false,
        };
        if accepted {
            let small_change = match rules.stopping {
                Stopping::Relative { tolerance, .. } => {
                    at_p.obj - trial_eval.obj <= tolerance * trial_eval.obj
                }
                Stopping::NewtonDecrement { tolerance, .. } => {
                    at_p.obj - trial_eval.obj < tolerance
                }
            };
            p = trial;
            cur = 1 - cur;
            buffers_at = true;
            problem.new_point(&p, &evals[cur]);
            new_point = true;
            lambda = match rules.stopping {
                Stopping::Relative { lambda_bounds, .. } => (lambda * 0.1).max(lambda_bounds.0),
                Stopping::NewtonDecrement { lambda_min, .. } => (lambda * 0.1).max(lambda_min),
            };
            if small_change {
                status = FitStatus::Converged;
                break;
            }
            if let Some(s) = problem.stop_at(&p) {
                status = s;
                break;
            }
        } else {
            match rules.stopping {
                Stopping::Relative {
                    tolerance: tol,
                    lambda_bounds,
                    ..
                } => {
                    lambda = (lambda * 10.0).min(lambda_bounds.1);
                    if let Some(obj) = trial_obj {
                        if obj > at_p.obj && obj - at_p.obj <= tol * at_p.obj {
                            // The objective is flat to within the tolerance around p.
                            status = FitStatus::Converged;
                            break;
                        }
                    }
                }
                Stopping::NewtonDecrement {
                    tolerance,
                    lambda_max,
                    ..
                } => {
                    lambda *= 10.0;
                    let small = problem.step_is_small(&d);
                    let flat = trial_obj.is_some_and(|obj| obj - at_p.obj < tolerance);
                    if (flat && small) || lambda > lambda_max {
                        status = if lambda > lambda_max {
                            FitStatus::Singular
                        } else {
                            FitStatus::Converged
                        };
                        break;
                    }
                }
            }
        }
    }
    LmOutcome {
        p,
        eval: evals[cur],
        status,
        iterations,
        buffers_at,
    }
}
