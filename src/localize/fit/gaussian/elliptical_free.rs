//! Elliptical Gaussian with a free orientation θ (thesis Eq. 2.86 with all seven parameters).
//!
//! Parameters (index: name, unit):
//! `0: x0` px, `1: y0` px, `2: sigma_x` px (along u), `3: sigma_y` px (along v), `4: amplitude`,
//! `5: background` (per pixel), `6: theta` rad (angle of the u axis from +x towards +y, kept in
//! `[−π/2, π/2)` because the model is π-periodic in θ).
//!
//! Model, point-sampled at pixel centres: `μ = A·exp(−u²/(2σx²) − v²/(2σy²)) + b`, `dx = x − x0`,
//! `dy = y − y0`, `u = cosθ·dx + sinθ·dy`, `v = −sinθ·dx + cosθ·dy`. Derivatives as for
//! [`super::EllipticalGaussian`], plus `∂u/∂θ = v`, `∂v/∂θ = −u`, so
//! `∂μ/∂θ = A·g·u·v·(1/σy² − 1/σx²)`.
//!
//! θ is not identifiable for a round spot (`σx = σy` makes `∂μ/∂θ ≡ 0`): such fits end
//! [`super::FitStatus::Singular`]; use [`super::EllipticalGaussian`] or [`super::SymmetricGaussian`] there.

use super::{constrain_gaussian, fastmath, planes, FitModel, Objective, PixelGrid, SpotMoments};
use std::f64::consts::{FRAC_PI_2, PI};

/// Elliptical Gaussian spot with free orientation; parameters
/// `[x0 px, y0 px, sigma_x px, sigma_y px, amplitude, background, theta rad]` (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EllipticalGaussianFreeTheta;

impl EllipticalGaussianFreeTheta {
    /// Index of `x0` (px).
    pub const X0: usize = 0;
    /// Index of `y0` (px).
    pub const Y0: usize = 1;
    /// Index of `sigma_x` (px, along u).
    pub const SIGMA_X: usize = 2;
    /// Index of `sigma_y` (px, along v).
    pub const SIGMA_Y: usize = 3;
    /// Index of `amplitude` (peak height above background).
    pub const AMPLITUDE: usize = 4;
    /// Index of `background` (per pixel).
    pub const BACKGROUND: usize = 5;
    /// Index of `theta` (rad).
    pub const THETA: usize = 6;

    /// The model (it has no fixed settings).
    pub fn new() -> Self {
        Self
    }
}

impl FitModel<7> for EllipticalGaussianFreeTheta {
    const PARAM_NAMES: [&'static str; 7] = [
        "x0",
        "y0",
        "sigma_x",
        "sigma_y",
        "amplitude",
        "background",
        "theta",
    ];

    fn value_and_gradient(&self, p: &[f64; 7], x: f64, y: f64, grad: &mut [f64; 7]) -> f64 {
        let [x0, y0, sx, sy, a, b, th] = *p;
        let (s, c) = th.sin_cos();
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
        grad[6] = ag * u * v * (iy2 - ix2);
        ag + b
    }

    #[inline(always)]
    fn evaluate_window(&self, p: &[f64; 7], grid: &PixelGrid, values: &mut [f64], jac: &mut [f64]) {
        let n = grid.len();
        let [jx, jy, jsx, jsy, ja, jb, jt] = planes::<_, 7>(jac, grid.stride(), n);
        let values = &mut values[..n];
        let [x0, y0, sx, sy, a, b, th] = *p;
        let (s, c) = th.sin_cos();
        let (ix2, iy2) = (1.0 / (sx * sx), 1.0 / (sy * sy));
        let (isx, isy) = (1.0 / sx, 1.0 / sy);
        let dt = iy2 - ix2;
        let (gxs, gys) = (&grid.x()[..n], &grid.y()[..n]);
        for i in 0..n {
            let (dx, dy) = (gxs[i] - x0, gys[i] - y0);
            let u = c * dx + s * dy;
            let v = c * dy - s * dx;
            let (uu, vv) = (u * ix2, v * iy2);
            let g = fastmath::exp(-0.5 * (u * uu + v * vv));
            let ag = a * g;
            values[i] = ag + b;
            jx[i] = ag * (c * uu - s * vv);
            jy[i] = ag * (s * uu + c * vv);
            jsx[i] = ag * u * uu * isx;
            jsy[i] = ag * v * vv * isy;
            ja[i] = g;
            jb[i] = 1.0;
            jt[i] = ag * u * v * dt;
        }
    }

    /// Moments as for the fixed-θ model; θ from the principal axis of the second moments
    /// (`½·atan2(2mxy, mxx − myy)`), with `σx ≥ σy` and an aspect ratio of at least 1.05 so that θ starts
    /// identifiable.
    fn initial_guess(&self, window: &[f32], width: usize, height: usize) -> [f64; 7] {
        let m = SpotMoments::of(window, width, height);
        let theta = 0.5 * (2.0 * m.mxy).atan2(m.mxx - m.myy);
        let mean = 0.5 * (m.mxx + m.myy);
        let dev = (0.25 * (m.mxx - m.myy).powi(2) + m.mxy * m.mxy).sqrt();
        let ratio = ((mean + dev) / (mean - dev)).sqrt();
        let ratio = if ratio.is_finite() {
            ratio.clamp(1.05, 2.0)
        } else {
            1.05
        };
        let sg = m.sigma_from_mass(width, height);
        let q = ratio.sqrt();
        let theta = if theta.is_finite() { theta } else { 0.0 };
        [m.x, m.y, sg * q, sg / q, m.amplitude, m.background, theta]
    }

    /// As [`super::EllipticalGaussian`], plus θ wrapped into `[−π/2, π/2)`.
    fn constrain(&self, p: &mut [f64; 7], width: usize, height: usize, objective: Objective) {
        let [_, _, sx, sy, a, b, th] = p;
        let mut sig = [*sx, *sy];
        constrain_gaussian(&mut sig, a, b, width, height, objective);
        [*sx, *sy] = sig;
        if th.is_finite() {
            *th -= PI * ((*th + FRAC_PI_2) / PI).floor();
        }
    }

    fn position(&self, p: &[f64; 7]) -> (f64, f64) {
        (p[0], p[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::fit::gaussian::tests::{
        check_jacobian, check_noise_free, check_window_matches_pointwise, render,
    };
    use crate::localize::fit::gaussian::{FitOptions, Fitter};
    use crate::localize::fit::FitStatus;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_params(rng: &mut ChaCha8Rng) -> [f64; 7] {
        [
            rng.gen_range(3.0..6.0),
            rng.gen_range(3.0..6.0),
            rng.gen_range(1.4..2.2),
            rng.gen_range(0.8..1.2),
            rng.gen_range(50.0..500.0),
            rng.gen_range(1.0..20.0),
            rng.gen_range(-1.5..1.5),
        ]
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for _ in 0..10 {
            let p = random_params(&mut rng);
            check_jacobian(&EllipticalGaussianFreeTheta, &p, 9, 9);
        }
    }

    #[test]
    fn window_kernel_matches_pointwise_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        for (w, h) in [(9, 9), (11, 7)] {
            let p = random_params(&mut rng);
            check_window_matches_pointwise(&EllipticalGaussianFreeTheta, &p, w, h);
        }
    }

    #[test]
    fn noise_free_recovery() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        for _ in 0..10 {
            let p = random_params(&mut rng);
            check_noise_free(&EllipticalGaussianFreeTheta, &p, 11, 11);
        }
    }

    /// A rotated spot: the fitted angle equals the true one modulo π, from the moment-based start.
    #[test]
    fn recovers_rotation_angle() {
        let mut fitter = Fitter::new(EllipticalGaussianFreeTheta, FitOptions::default()).unwrap();
        for theta in [-1.2, -0.6, 0.35, 0.8, 1.4] {
            let truth = [5.3, 5.8, 2.0, 1.0, 200.0, 5.0, theta];
            let win = render(&EllipticalGaussianFreeTheta, &truth, 11, 11);
            let r = fitter.fit(&win, 11, 11, None);
            assert_eq!(r.status, FitStatus::Converged, "theta {theta}");
            let mut d = r.params[6] - theta;
            d -= PI * (d / PI).round();
            assert!(d.abs() < 1e-7, "theta {theta}: fitted {}", r.params[6]);
            assert!((r.params[2] - 2.0).abs() < 1e-6 && (r.params[3] - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn constrain_wraps_angle() {
        let m = EllipticalGaussianFreeTheta;
        let mut p = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.3 + 3.0 * PI];
        m.constrain(&mut p, 9, 9, Objective::LeastSquares);
        assert!((p[6] - 0.3).abs() < 1e-12);
        p[6] = FRAC_PI_2;
        m.constrain(&mut p, 9, 9, Objective::LeastSquares);
        assert!((p[6] + FRAC_PI_2).abs() < 1e-12);
    }
}
