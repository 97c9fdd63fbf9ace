//! Circularly symmetric Gaussian (the usual 2D SMLM spot model).
//!
//! Parameters (index: name, unit): `0: x0` px, `1: y0` px, `2: sigma` px, `3: amplitude` (peak height
//! above background), `4: background` (per pixel).
//!
//! Model, point-sampled at pixel centres: `μ = A·exp(−(dx² + dy²)/(2σ²)) + b`, `dx = x − x0`,
//! `dy = y − y0`. Derivatives with `g = exp(…)`: `∂μ/∂x0 = A·g·dx/σ²`, `∂μ/∂y0 = A·g·dy/σ²`,
//! `∂μ/∂σ = A·g·(dx² + dy²)/σ³`, `∂μ/∂A = g`, `∂μ/∂b = 1`. The exponential always separates into a column
//! factor times a row factor
//! (used for window sides up to 64 px).

use super::{
    constrain_gaussian, fastmath, planes, separable_exps, FitModel, Objective, PixelGrid,
    SpotMoments, SEPARABLE_MAX,
};

/// Symmetric Gaussian spot; parameters `[x0 px, y0 px, sigma px, amplitude, background]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SymmetricGaussian;

impl SymmetricGaussian {
    /// Index of `x0` (px).
    pub const X0: usize = 0;
    /// Index of `y0` (px).
    pub const Y0: usize = 1;
    /// Index of `sigma` (px).
    pub const SIGMA: usize = 2;
    /// Index of `amplitude` (peak height above background).
    pub const AMPLITUDE: usize = 3;
    /// Index of `background` (per pixel).
    pub const BACKGROUND: usize = 4;

    /// The model (it has no fixed settings).
    pub fn new() -> Self {
        Self
    }
}

impl FitModel<5> for SymmetricGaussian {
    const PARAM_NAMES: [&'static str; 5] = ["x0", "y0", "sigma", "amplitude", "background"];

    fn value_and_gradient(&self, p: &[f64; 5], x: f64, y: f64, grad: &mut [f64; 5]) -> f64 {
        let [x0, y0, sg, a, b] = *p;
        let (dx, dy) = (x - x0, y - y0);
        let is2 = 1.0 / (sg * sg);
        let r2 = dx * dx + dy * dy;
        let g = (-0.5 * r2 * is2).exp();
        let ag = a * g;
        grad[0] = ag * dx * is2;
        grad[1] = ag * dy * is2;
        grad[2] = ag * r2 * is2 / sg;
        grad[3] = g;
        grad[4] = 1.0;
        ag + b
    }

    #[inline(always)]
    fn evaluate_window(&self, p: &[f64; 5], grid: &PixelGrid, values: &mut [f64], jac: &mut [f64]) {
        let n = grid.len();
        let [jx, jy, js, ja, jb] = planes::<_, 5>(jac, grid.stride(), n);
        let values = &mut values[..n];
        let [x0, y0, sg, a, b] = *p;
        let is2 = 1.0 / (sg * sg);
        let is1 = 1.0 / sg;
        let (gxs, gys) = (&grid.x()[..n], &grid.y()[..n]);
        if let Some((ex, ey)) = separable_exps(grid, x0, y0, 0.5 * is2, 0.5 * is2) {
            let (cols, rows) = (&grid.cols()[..n], &grid.rows()[..n]);
            for i in 0..n {
                let (dx, dy) = (gxs[i] - x0, gys[i] - y0);
                let g = ex[cols[i] as usize % SEPARABLE_MAX] * ey[rows[i] as usize % SEPARABLE_MAX];
                let ag = a * g;
                let (t1, t2) = (ag * dx * is2, ag * dy * is2);
                values[i] = ag + b;
                jx[i] = t1;
                jy[i] = t2;
                js[i] = (t1 * dx + t2 * dy) * is1;
                ja[i] = g;
                jb[i] = 1.0;
            }
            return;
        }
        for i in 0..n {
            let (dx, dy) = (gxs[i] - x0, gys[i] - y0);
            let r2 = dx * dx + dy * dy;
            let g = fastmath::exp(-0.5 * r2 * is2);
            let ag = a * g;
            let (t1, t2) = (ag * dx * is2, ag * dy * is2);
            values[i] = ag + b;
            jx[i] = t1;
            jy[i] = t2;
            js[i] = (t1 * dx + t2 * dy) * is1;
            ja[i] = g;
            jb[i] = 1.0;
        }
    }

    /// Centroid of the background-subtracted window; background = mean of the border pixels; amplitude =
    /// peak − background; σ from the signal mass (`mass = 2π·A·σ²`).
    fn initial_guess(&self, window: &[f32], width: usize, height: usize) -> [f64; 5] {
        let m = SpotMoments::of(window, width, height);
        [
            m.x,
            m.y,
            m.sigma_from_mass(width, height),
            m.amplitude,
            m.background,
        ]
    }

    /// `sigma ∈ [0.3, 2·max(w, h)]` px, `amplitude ≥ 1e-10`, MLE: `background ≥ 1e-3`.
    fn constrain(&self, p: &mut [f64; 5], width: usize, height: usize, objective: Objective) {
        let [_, _, sg, a, b] = p;
        let mut sig = [*sg];
        constrain_gaussian(&mut sig, a, b, width, height, objective);
        *sg = sig[0];
    }

    fn position(&self, p: &[f64; 5]) -> (f64, f64) {
        (p[0], p[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::fit::gaussian::tests::{
        check_jacobian, check_noise_free, check_window_matches_pointwise,
    };
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_params(rng: &mut ChaCha8Rng) -> [f64; 5] {
        [
            rng.gen_range(3.0..6.0),
            rng.gen_range(3.0..6.0),
            rng.gen_range(0.8..2.0),
            rng.gen_range(50.0..500.0),
            rng.gen_range(1.0..20.0),
        ]
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        for _ in 0..10 {
            let p = random_params(&mut rng);
            check_jacobian(&SymmetricGaussian, &p, 9, 9);
        }
    }

    #[test]
    fn window_kernel_matches_pointwise_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        for (w, h) in [(9, 9), (7, 11), (70, 3)] {
            let p = random_params(&mut rng);
            check_window_matches_pointwise(&SymmetricGaussian, &p, w, h);
        }
    }

    #[test]
    fn noise_free_recovery() {
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        for _ in 0..10 {
            let p = random_params(&mut rng);
            check_noise_free(&SymmetricGaussian, &p, 9, 9);
        }
    }
}
