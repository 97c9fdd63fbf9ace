//! Elliptical Gaussian with a fixed orientation θ: the default spot model of the thesis (Eq. 2.86 with θ
//! fixed, because the orientation of a deconvolved cubic-phase-mask spot is set by the mask, §2.6.2).
//!
//! Parameters (index: name, unit):
//! `0: x0` px, `1: y0` px (spot centre, window pixel-centre coordinates), `2: sigma_x` px (width along the
//! rotated u axis), `3: sigma_y` px (along v), `4: amplitude` (peak height above background, intensity
//! units), `5: background` (intensity units per pixel).
//!
//! Model, point-sampled at pixel centres `(x, y)`:
//! `μ = A·exp(−u²/(2σx²) − v²/(2σy²)) + b`, with `dx = x − x0`, `dy = y − y0`,
//! `u = cosθ·dx + sinθ·dy`, `v = −sinθ·dx + cosθ·dy`.
//!
//! Derivatives, with `g = exp(…)`:
//! `∂μ/∂x0 = A·g·(cosθ·u/σx² − sinθ·v/σy²)`, `∂μ/∂y0 = A·g·(sinθ·u/σx² + cosθ·v/σy²)`,
//! `∂μ/∂σx = A·g·u²/σx³`, `∂μ/∂σy = A·g·v²/σy³`, `∂μ/∂A = g`, `∂μ/∂b = 1`.
//!
//! When `sinθ = 0` the exponential separates into a column factor times a row factor, so a window needs
//! only `width + height` exponentials instead of `width·height` (for sides up to 64 px).

use super::{
    constrain_gaussian, fastmath, planes, separable_exps, single, FitError, FitModel, FitOptions,
    FitResult, Objective, PixelGrid, SingleScratch, SpotMoments, SEPARABLE_MAX,
};

/// Elliptical Gaussian spot with fixed orientation `theta_rad`; parameters
/// `[x0 px, y0 px, sigma_x px, sigma_y px, amplitude, background]` (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EllipticalGaussian {
    theta_rad: f64,
    sin: f64,
    cos: f64,
}

impl EllipticalGaussian {
    /// Index of `x0` (px).
    pub const X0: usize = 0;
    /// Index of `y0` (px).
    pub const Y0: usize = 1;
    /// Index of `sigma_x` (px, along the rotated u axis).
    pub const SIGMA_X: usize = 2;
    /// Index of `sigma_y` (px, along the rotated v axis).
    pub const SIGMA_Y: usize = 3;
    /// Index of `amplitude` (peak height above background).
    pub const AMPLITUDE: usize = 4;
    /// Index of `background` (per pixel).
    pub const BACKGROUND: usize = 5;

    /// A model whose u axis is rotated by `theta_rad` (radians, counter-clockwise from +x towards +y).
    ///
    /// # Errors
    /// [`FitError::InvalidModel`] if `theta_rad` is not finite.
    pub fn new(theta_rad: f64) -> Result<Self, FitError> {
        if !theta_rad.is_finite() {
            return Err(FitError::InvalidModel("theta_rad must be finite"));
        }
        let (sin, cos) = theta_rad.sin_cos();
        Ok(Self {
            theta_rad,
            sin,
            cos,
        })
    }

    /// The fixed orientation (radians).
    pub fn theta_rad(&self) -> f64 {
        self.theta_rad
    }

    /// The initial guess of [`FitModel::initial_guess`] from the window's moments: centroid,
    /// `σx·σy` from the signal mass, their ratio from the second moments along u and v.
    #[inline(always)]
    pub(crate) fn guess_from_moments(
        &self,
        m: &SpotMoments,
        width: usize,
        height: usize,
    ) -> [f64; 6] {
        let (s, c) = (self.sin, self.cos);
        let muu = c * c * m.mxx + 2.0 * c * s * m.mxy + s * s * m.myy;
        let mvv = s * s * m.mxx - 2.0 * c * s * m.mxy + c * c * m.myy;
        let ratio = (muu / mvv).sqrt();
        let ratio = if ratio.is_finite() {
            ratio.clamp(0.5, 2.0)
        } else {
            1.0
        };
        let sg = m.sigma_from_mass(width, height);
        let q = ratio.sqrt();
        [m.x, m.y, sg * q, sg / q, m.amplitude, m.background]
    }

    /// `(sin θ, cos θ)`.
    pub(crate) fn sin_cos(&self) -> (f64, f64) {
        (self.sin, self.cos)
    }

    /// Total signal `2π·A·σx·σy` of the (continuous) Gaussian, in intensity units.
    pub fn integrated_intensity(params: &[f64; 6]) -> f64 {
        2.0 * std::f64::consts::PI * params[4] * params[2] * params[3]
    }
}

impl FitModel<6> for EllipticalGaussian {
    const PARAM_NAMES: [&'static str; 6] =
        ["x0", "y0", "sigma_x", "sigma_y", "amplitude", "background"];

    fn value_and_gradient(&self, p: &[f64; 6], x: f64, y: f64, grad: &mut [f64; 6]) -> f64 {
        let [x0, y0, sx, sy, a, b] = *p;
        let (s, c) = (self.sin, self.cos);
        let (dx, dy) = (x - x0, y - y0);
        let u = c * dx + s * dy;
        let v = c * dy - s * dx;
        let (ix2, iy2) = (1.0 / (sx * sx), 1.0 / (sy * sy));
        let (uu, vv) = (u * ix2, v * iy2);
        let g = (-0.5 * (u * uu + v * vv)).exp();
        let ag = a * g;
        grad[0] = ag * (c * uu - s * vv);
        grad[1] = ag * (s * uu + c * vv);
        grad[2] = ag * u * uu / sx;
        grad[3] = ag * v * vv / sy;
        grad[4] = g;
        grad[5] = 1.0;
        ag + b
    }

    #[inline(always)]
    fn evaluate_window(&self, p: &[f64; 6], grid: &PixelGrid, values: &mut [f64], jac: &mut [f64]) {
        let n = grid.len();
        let [jx, jy, jsx, jsy, ja, jb] = planes::<_, 6>(jac, grid.stride(), n);
        let values = &mut values[..n];
        let [x0, y0, sx, sy, a, b] = *p;
        let (ix2, iy2) = (1.0 / (sx * sx), 1.0 / (sy * sy));
        let (isx, isy) = (1.0 / sx, 1.0 / sy);
        let (gxs, gys) = (&grid.x()[..n], &grid.y()[..n]);
        if self.sin == 0.0 {
            if let Some((ex, ey)) = separable_exps(grid, x0, y0, 0.5 * ix2, 0.5 * iy2) {
                // θ = 0 (or π): u = ±dx, v = ±dy (the signs cancel in μ and J) and
                // g = gx(column)·gy(row): w + h exponentials instead of w·h.
                let (cols, rows) = (&grid.cols()[..n], &grid.rows()[..n]);
                for i in 0..n {
                    let (dx, dy) = (gxs[i] - x0, gys[i] - y0);
                    let g =
                        ex[cols[i] as usize % SEPARABLE_MAX] * ey[rows[i] as usize % SEPARABLE_MAX];
                    let ag = a * g;
                    let (t1, t2) = (ag * dx * ix2, ag * dy * iy2);
                    values[i] = ag + b;
                    jx[i] = t1;
                    jy[i] = t2;
                    jsx[i] = t1 * dx * isx;
                    jsy[i] = t2 * dy * isy;
                    ja[i] = g;
                    jb[i] = 1.0;
                }
                return;
            }
        }
        let (s, c) = (self.sin, self.cos);
        for i in 0..n {
            let (dx, dy) = (gxs[i] - x0, gys[i] - y0);
            let u = c * dx + s * dy;
            let v = c * dy - s * dx;
            let (uu, vv) = (u * ix2, v * iy2);
            let g = fastmath::exp(-0.5 * (u * uu + v * vv));
            let ag = a * g;
            let (t1, t2) = (ag * uu, ag * vv);
            values[i] = ag + b;
            jx[i] = c * t1 - s * t2;
            jy[i] = s * t1 + c * t2;
            jsx[i] = t1 * u * isx;
            jsy[i] = t2 * v * isy;
            ja[i] = g;
            jb[i] = 1.0;
        }
    }

    /// Centroid of the background-subtracted window; background = mean of the border pixels; amplitude =
    /// peak − background; `σx·σy` from the signal mass, their ratio from the second moments along u and v.
    fn initial_guess(&self, window: &[f32], width: usize, height: usize) -> [f64; 6] {
        self.guess_from_moments(&SpotMoments::of(window, width, height), width, height)
    }

    /// `sigma_x, sigma_y ∈ [0.3, 2·max(w, h)]` px, `amplitude ≥ 1e-10`, MLE: `background ≥ 1e-3`.
    fn constrain(&self, p: &mut [f64; 6], width: usize, height: usize, objective: Objective) {
        let [_, _, sx, sy, a, b] = p;
        let mut sig = [*sx, *sy];
        constrain_gaussian(&mut sig, a, b, width, height, objective);
        [*sx, *sy] = sig;
    }

    fn position(&self, p: &[f64; 6]) -> (f64, f64) {
        (p[0], p[1])
    }

    /// Least squares in single precision (`src/fit/single.rs`) unless `opts` ask for `f64`.
    #[inline(always)]
    fn fit_single_precision(
        &self,
        opts: &FitOptions,
        scratch: &mut SingleScratch,
        window: &[f32],
        width: usize,
        height: usize,
        init: Option<&[f64; 6]>,
    ) -> Option<FitResult<6>> {
        single::fit_elliptical(self, opts, scratch, window, width, height, init)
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

    fn random_params(rng: &mut ChaCha8Rng) -> [f64; 6] {
        [
            rng.gen_range(3.0..6.0),
            rng.gen_range(3.0..6.0),
            rng.gen_range(0.8..2.0),
            rng.gen_range(0.8..2.0),
            rng.gen_range(20.0..500.0),
            rng.gen_range(-5.0..20.0),
        ]
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for theta in [0.0, 0.4, -1.1, std::f64::consts::FRAC_PI_2] {
            let m = EllipticalGaussian::new(theta).unwrap();
            for _ in 0..5 {
                let p = random_params(&mut rng);
                check_jacobian(&m, &p, 9, 9);
            }
        }
    }

    #[test]
    fn window_kernel_matches_pointwise_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for theta in [0.0, std::f64::consts::PI, 0.7] {
            let m = EllipticalGaussian::new(theta).unwrap();
            for (w, h) in [(9, 9), (7, 11), (13, 5)] {
                let p = random_params(&mut rng);
                check_window_matches_pointwise(&m, &p, w, h);
            }
        }
    }

    #[test]
    fn noise_free_recovery() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        for theta in [0.0, 0.5, -0.9] {
            let m = EllipticalGaussian::new(theta).unwrap();
            for _ in 0..10 {
                let mut p = random_params(&mut rng);
                p[4] = rng.gen_range(50.0..500.0);
                p[5] = rng.gen_range(1.0..20.0);
                check_noise_free(&m, &p, 11, 11);
            }
        }
    }

    #[test]
    fn rejects_non_finite_angle() {
        assert!(EllipticalGaussian::new(f64::NAN).is_err());
        assert!(EllipticalGaussian::new(f64::INFINITY).is_err());
    }
}
