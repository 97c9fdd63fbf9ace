//! Pixel noise model of the bound: shot noise plus the camera's read noise, ADU rounding and EM excess noise.
//!
//! A pixel with expected photoelectrons `ν` (signal + background) is read as `e = m + r` with `m` the
//! (EM-amplified) photoelectrons, `Var m = F²·ν` (`F² = 1` without EM gain), `r ~ N(0, σ_r²)` the read noise,
//! and then rounded to whole ADU of `q` e⁻ each, which adds `q²/12` e⁻². The Fisher information uses the
//! shifted-Poisson (Gaussian-variance) approximation of Smith et al. (2010) and Huang et al. (2013):
//!
//! `I = Σ_k ∂ν_k/∂θ·∂ν_k/∂θᵀ / (F²·ν_k + σ²)`,  `σ² = σ_r² + q²/12`.
//!
//! With `F² = 1` and `σ² = 0` it is the Poisson information exactly. The approximation is accurate when
//! `ν + σ²` is more than a few e⁻ (it is exact for Gaussian data and for Poisson data, and within a few per cent
//! in between); for `F² = 2` it is the high-gain EMCCD rule of Mortensen et al. (2010), the Poisson variance
//! doubled. The dependence of the variance on θ is not counted as information, as neither shot noise nor
//! the gain register carries any beyond `∂ν`.

use nalgebra::DMatrix;
use serde::Serialize;

use crate::instrument::setup::CameraSpec;

/// Camera noise of every pixel, input-referred (e⁻); [`PixelNoise::POISSON`] is the shot-noise-only model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PixelNoise {
    /// RMS read noise (e⁻).
    pub read_noise_e: f64,
    /// Size of one ADU step (e⁻ per ADU); rounding to whole ADU adds `q²/12` e⁻²; 0 = not digitised.
    pub adu_step_e: f64,
    /// Excess-noise factor F² of an EM gain register (1 = none, 2 = high gain), multiplying the shot noise.
    pub excess_factor: f64,
}

impl PixelNoise {
    /// Shot noise only (the Poisson bound of thesis §2.5).
    pub const POISSON: PixelNoise = PixelNoise {
        read_noise_e: 0.0,
        adu_step_e: 0.0,
        excess_factor: 1.0,
    };

    /// The setup camera's noise: `read_noise_e`, the ADU step `sensitivity_e_per_adu` and `em_excess_noise`.
    /// A per-pixel sCMOS `variance_map` is not read: the bound does not place the emitter on the sensor, so
    /// the uniform `read_noise_e` stands for it.
    pub fn from_camera(camera: &CameraSpec) -> PixelNoise {
        PixelNoise {
            read_noise_e: camera.read_noise_e,
            adu_step_e: camera.sensitivity_e_per_adu,
            excess_factor: camera.em_excess_noise.unwrap_or(1.0).max(1.0),
        }
    }

    /// Variance added to every pixel's (amplified) shot noise: `σ_r² + q²/12` (e⁻²).
    pub fn added_variance_e2(&self) -> f64 {
        self.read_noise_e * self.read_noise_e + self.adu_step_e * self.adu_step_e / 12.0
    }

    /// `Err(description)` unless every field is finite, the read noise and ADU step are ≥ 0 and F² ≥ 1.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !ok(self.read_noise_e) {
            return Err(format!(
                "read noise must be ≥ 0 e⁻, got {}",
                self.read_noise_e
            ));
        }
        if !ok(self.adu_step_e) {
            return Err(format!("ADU step must be ≥ 0 e⁻, got {}", self.adu_step_e));
        }
        if !(self.excess_factor.is_finite() && self.excess_factor >= 1.0) {
            return Err(format!(
                "excess-noise factor F² must be ≥ 1, got {}",
                self.excess_factor
            ));
        }
        Ok(())
    }

    /// One-line description, e.g. `Poisson + read noise 1.5 e⁻ + ADU step 2 e⁻ (σ² 2.58 e⁻²)`.
    pub fn describe(&self) -> String {
        let mut s = String::from("Poisson");
        if self.excess_factor > 1.0 {
            s += &format!(" × EM excess F² {}", self.excess_factor);
        }
        if self.read_noise_e > 0.0 {
            s += &format!(" + read noise {} e⁻", self.read_noise_e);
        }
        if self.adu_step_e > 0.0 {
            s += &format!(" + ADU step {} e⁻", self.adu_step_e);
        }
        let v = self.added_variance_e2();
        if v > 0.0 {
            s += &format!(" (σ² {v:.3} e⁻²)");
        }
        s
    }
}

/// Fisher information of pixels with expectations `nu` (e⁻) and derivative images `dnu[j]` (same length as
/// `nu`) under `noise`: `Σ_k ∂ν_k ∂ν_kᵀ / (F²·max(ν_k, 0) + σ²)`. Pixels whose variance is 0 (no light, no
/// camera noise) or not finite carry no information and are skipped.
pub fn fisher_information(nu: &[f64], dnu: &[&[f64]], noise: &PixelNoise) -> DMatrix<f64> {
    let p = dnu.len();
    let added = noise.added_variance_e2();
    if let [a, b, c] = dnu {
        return fisher_3(nu, [*a, *b, *c], noise.excess_factor, added);
    }
    let mut m = DMatrix::zeros(p, p);
    for k in 0..nu.len() {
        let v = noise.excess_factor * nu[k].max(0.0) + added;
        if v <= 0.0 || !v.is_finite() {
            continue;
        }
        for i in 0..p {
            let di = dnu[i][k] / v;
            if di == 0.0 {
                continue;
            }
            for j in i..p {
                m[(i, j)] += di * dnu[j][k];
            }
        }
    }
    for i in 0..p {
        for j in 0..i {
            m[(i, j)] = m[(j, i)];
        }
    }
    m
}

/// [`fisher_information`] for three parameters with the sums in local variables (the same terms in the
/// same order, so the same result; this is the inner loop of every (x, y, z) bound).
fn fisher_3(nu: &[f64], d: [&[f64]; 3], excess: f64, added: f64) -> DMatrix<f64> {
    let mut s = [0.0; 6];
    for (k, &n) in nu.iter().enumerate() {
        let v = excess * n.max(0.0) + added;
        if v <= 0.0 || !v.is_finite() {
            continue;
        }
        let g = [d[0][k], d[1][k], d[2][k]];
        let d0 = g[0] / v;
        if d0 != 0.0 {
            s[0] += d0 * g[0];
            s[1] += d0 * g[1];
            s[2] += d0 * g[2];
        }
        let d1 = g[1] / v;
        if d1 != 0.0 {
            s[3] += d1 * g[1];
            s[4] += d1 * g[2];
        }
        let d2 = g[2] / v;
        if d2 != 0.0 {
            s[5] += d2 * g[2];
        }
    }
    DMatrix::from_row_slice(
        3,
        3,
        &[s[0], s[1], s[2], s[1], s[3], s[4], s[2], s[4], s[5]],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::instrument::crlb::bounds_from_fisher;

    /// Pixel-integrated 2D Gaussian spot (σ `sigma`, pixel `a`, `n` photons, background `b`, all nm or e⁻) on a
    /// `w × w` grid: expectations and exact derivatives with respect to the emitter's x and y.
    fn gaussian_spot(sigma: f64, a: f64, n: f64, b: f64, w: usize) -> [Vec<f64>; 3] {
        let (xe, ye) = ((w as f64 / 2.0 - 0.2) * a, (w as f64 / 2.0 + 0.1) * a);
        let s2 = std::f64::consts::SQRT_2 * sigma;
        let g = |x: f64| {
            (-(x * x) / (2.0 * sigma * sigma)).exp() / ((2.0 * std::f64::consts::PI).sqrt() * sigma)
        };
        let (mut nu, mut dx, mut dy) = (vec![0.0; w * w], vec![0.0; w * w], vec![0.0; w * w]);
        for r in 0..w {
            for c in 0..w {
                let (x0, x1) = (c as f64 * a - xe, (c + 1) as f64 * a - xe);
                let (y0, y1) = (r as f64 * a - ye, (r + 1) as f64 * a - ye);
                let ex = 0.5 * (libm::erf(x1 / s2) - libm::erf(x0 / s2));
                let ey = 0.5 * (libm::erf(y1 / s2) - libm::erf(y0 / s2));
                nu[r * w + c] = n * ex * ey + b;
                dx[r * w + c] = n * (g(x0) - g(x1)) * ey;
                dy[r * w + c] = n * ex * (g(y0) - g(y1));
            }
        }
        [nu, dx, dy]
    }

    fn lateral_bounds(spot: &[Vec<f64>; 3], noise: &PixelNoise) -> [f64; 2] {
        let f = fisher_information(&spot[0], &[&spot[1], &spot[2]], noise);
        let b = bounds_from_fisher(&f);
        [b[0].expect("finite σx"), b[1].expect("finite σy")]
    }

    /// Mortensen et al. (2010) information limit of a pixelated Gaussian on Poisson data with uniform
    /// background `b`: var = σa²/N · [1 + ∫₀¹ ln t / (1 + t/τ) dt]⁻¹, σa² = σ² + a²/12, τ = 2πσa²b/(N a²).
    fn mortensen_var(sigma: f64, a: f64, n: f64, b: f64) -> f64 {
        let sa2 = sigma * sigma + a * a / 12.0;
        let tau = 2.0 * std::f64::consts::PI * sa2 * b / (n * a * a);
        let k = 200_000;
        let integral: f64 = (0..k)
            .map(|i| {
                let t = (i as f64 + 0.5) / k as f64;
                t.ln() / (1.0 + t / tau) / k as f64
            })
            .sum();
        sa2 / n / (1.0 + integral)
    }

    #[test]
    fn read_noise_acts_as_background_variance_in_the_mortensen_limit() {
        // Under the shifted-Poisson model a read-noise variance σ² adds to the background's: the bound of a
        // spot with background b and read noise σ is Mortensen's Poisson limit at background b + σ² (+ q²/12).
        let (sigma, a, n, b) = (130.0, 100.0, 2000.0, 2.0);
        let spot = gaussian_spot(sigma, a, n, b, 41);
        let noise = PixelNoise {
            read_noise_e: 1.5,
            adu_step_e: 2.0,
            excess_factor: 1.0,
        };
        let added = 1.5 * 1.5 + 4.0 / 12.0;
        assert!((noise.added_variance_e2() - added).abs() < 1e-15);
        let expect = mortensen_var(sigma, a, n, b + added).sqrt();
        let poisson = mortensen_var(sigma, a, n, b).sqrt();
        for v in lateral_bounds(&spot, &noise) {
            assert!((v / expect - 1.0).abs() < 0.03, "{v} vs {expect}");
            // The read noise costs precision that the Poisson bound does not see (≈ 5 % here).
            assert!(v > 1.03 * poisson, "{v} vs Poisson {poisson}");
        }
    }

    #[test]
    fn read_noise_dominated_bound_is_the_gaussian_least_squares_limit() {
        // σ_r² ≫ ν: the data are Gaussian with variance σ_r², and the bound tends to the closed form
        // var = 8π·σa⁴·σ_r² / (N²·a²) (Thompson et al. 2002, background-noise term; σa² = σ² + a²/12).
        let (sigma, a, n) = (130.0, 40.0, 5000.0);
        let spot = gaussian_spot(sigma, a, n, 0.0, 61);
        let read = 300.0;
        let noise = PixelNoise {
            read_noise_e: read,
            adu_step_e: 0.0,
            excess_factor: 1.0,
        };
        let sa2 = sigma * sigma + a * a / 12.0;
        let expect =
            (8.0 * std::f64::consts::PI * sa2 * sa2 * read * read / (n * n * a * a)).sqrt();
        for v in lateral_bounds(&spot, &noise) {
            assert!((v / expect - 1.0).abs() < 0.01, "{v} vs {expect}");
        }
    }

    #[test]
    fn high_gain_em_excess_doubles_the_variance() {
        // Mortensen et al. (2010): at high EM gain (F² = 2) the variance is twice the Poisson one.
        let (sigma, a, n, b) = (130.0, 100.0, 2000.0, 5.0);
        let spot = gaussian_spot(sigma, a, n, b, 41);
        let em = PixelNoise {
            excess_factor: 2.0,
            ..PixelNoise::POISSON
        };
        let expect = (2.0 * mortensen_var(sigma, a, n, b)).sqrt();
        let pois = lateral_bounds(&spot, &PixelNoise::POISSON);
        for (v, p) in lateral_bounds(&spot, &em).into_iter().zip(pois) {
            assert!((v / expect - 1.0).abs() < 0.05, "{v} vs {expect}");
            assert!((v / p - 2f64.sqrt()).abs() < 1e-12, "{v} vs {p}");
        }
    }

    #[test]
    fn zero_camera_noise_is_the_poisson_information_bit_for_bit() {
        let spot = gaussian_spot(130.0, 100.0, 2000.0, 0.0, 21);
        let (nu, dx, dy) = (&spot[0], &spot[1], &spot[2]);
        let f = fisher_information(nu, &[dx, dy], &PixelNoise::POISSON);
        // The Poisson sum written out: Σ ∂ν ∂νᵀ / ν over pixels with ν > 0.
        let mut m = [[0.0f64; 2]; 2];
        for k in 0..nu.len() {
            if nu[k] > 0.0 {
                let d = [dx[k] / nu[k], dy[k] / nu[k]];
                m[0][0] += d[0] * dx[k];
                m[0][1] += d[0] * dy[k];
                m[1][1] += d[1] * dy[k];
            }
        }
        assert_eq!(f[(0, 0)], m[0][0]);
        assert_eq!(f[(0, 1)], m[0][1]);
        assert_eq!(f[(1, 0)], m[0][1]);
        assert_eq!(f[(1, 1)], m[1][1]);
    }

    #[test]
    fn camera_noise_comes_from_the_setup_and_is_validated() {
        let mut cam = crate::instrument::setup::Setup::demo().camera;
        cam.read_noise_e = 1.5;
        cam.sensitivity_e_per_adu = 2.0;
        cam.em_excess_noise = None;
        let n = PixelNoise::from_camera(&cam);
        assert_eq!(
            (n.read_noise_e, n.adu_step_e, n.excess_factor),
            (1.5, 2.0, 1.0)
        );
        assert!(n.validate().is_ok());
        assert!(
            n.describe().contains("read noise 1.5 e⁻"),
            "{}",
            n.describe()
        );
        cam.em_excess_noise = Some(2.0);
        assert_eq!(PixelNoise::from_camera(&cam).excess_factor, 2.0);
        for bad in [
            PixelNoise {
                read_noise_e: -1.0,
                ..n
            },
            PixelNoise {
                adu_step_e: f64::NAN,
                ..n
            },
            PixelNoise {
                excess_factor: 0.5,
                ..n
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        assert_eq!(PixelNoise::POISSON.describe(), "Poisson");
    }
}
