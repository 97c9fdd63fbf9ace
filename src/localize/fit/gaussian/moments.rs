//! What the Gaussian models share: the window moments behind their initial guesses ([`SpotMoments`]) and
//! their feasible set (widths, amplitude, background under MLE).

use super::Objective;

/// Moments of a window used by the Gaussian models' initial guesses.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SpotMoments {
    /// Background-subtracted centroid x (px).
    pub x: f64,
    /// Background-subtracted centroid y (px).
    pub y: f64,
    /// Peak value minus background (≥ a tiny positive number).
    pub amplitude: f64,
    /// Mean of the border pixels.
    pub background: f64,
    /// Second central moments (px²) of the positive background-subtracted signal.
    pub mxx: f64,
    /// See `mxx`.
    pub myy: f64,
    /// See `mxx`.
    pub mxy: f64,
    /// Sum of the positive background-subtracted signal.
    pub mass: f64,
}

impl SpotMoments {
    /// Moments of a finite `width × height` window (`window.len() == width·height ≥ 1`); all NaN if the
    /// size does not match (never panics).
    pub(crate) fn of(window: &[f32], width: usize, height: usize) -> Self {
        if width == 0 || height == 0 || width.checked_mul(height) != Some(window.len()) {
            return Self {
                x: f64::NAN,
                y: f64::NAN,
                amplitude: f64::NAN,
                background: f64::NAN,
                mxx: f64::NAN,
                myy: f64::NAN,
                mxy: f64::NAN,
                mass: f64::NAN,
            };
        }
        // Pass 1: peak, total, and the background = mean of the border ring (the whole window if it is
        // thinner than 3 px).
        let mut peak = f32::NEG_INFINITY;
        let mut total = 0.0f64;
        for row in window.chunks_exact(width) {
            let mut rs = 0.0f32;
            for &v in row {
                peak = peak.max(v);
                rs += v;
            }
            total += f64::from(rs);
        }
        let background = if width < 3 || height < 3 {
            total / window.len() as f64
        } else {
            let mut ring = 0.0f64;
            for &v in window[..width]
                .iter()
                .chain(&window[(height - 1) * width..])
            {
                ring += f64::from(v);
            }
            for r in 1..height - 1 {
                ring += f64::from(window[r * width]) + f64::from(window[r * width + width - 1]);
            }
            ring / (2 * width + 2 * (height - 2)) as f64
        };
        let amplitude = (f64::from(peak) - background).max(1e-9 * (1.0 + background.abs()));
        // Pass 2: raw moments of the positive background-subtracted signal.
        let (mut m0, mut mx, mut my, mut mxx, mut myy, mut mxy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (r, row) in window.chunks_exact(width).enumerate() {
            let y = r as f64 + 0.5;
            let (mut s0, mut sx, mut sxx) = (0.0, 0.0, 0.0);
            for (c, &v) in row.iter().enumerate() {
                let w = (f64::from(v) - background).max(0.0);
                let x = c as f64 + 0.5;
                s0 += w;
                sx += w * x;
                sxx += w * x * x;
            }
            m0 += s0;
            mx += sx;
            mxx += sxx;
            my += s0 * y;
            myy += s0 * y * y;
            mxy += sx * y;
        }
        if m0 > 0.0 {
            let (x, y) = (mx / m0, my / m0);
            Self {
                x,
                y,
                amplitude,
                background,
                mxx: (mxx / m0 - x * x).max(0.0),
                myy: (myy / m0 - y * y).max(0.0),
                mxy: mxy / m0 - x * y,
                mass: m0,
            }
        } else {
            Self {
                x: width as f64 * 0.5,
                y: height as f64 * 0.5,
                amplitude,
                background,
                mxx: 0.0,
                myy: 0.0,
                mxy: 0.0,
                mass: 0.0,
            }
        }
    }

    /// Geometric-mean Gaussian width `√(σx·σy)` implied by mass and amplitude (`mass = 2π·A·σx·σy`), px,
    /// clamped to `[0.5, max(width, height)/2]`.
    pub(crate) fn sigma_from_mass(&self, width: usize, height: usize) -> f64 {
        let hi = (width.max(height) as f64 * 0.5).max(0.5);
        let s = (self.mass / (2.0 * std::f64::consts::PI * self.amplitude)).sqrt();
        if s.is_finite() {
            s.clamp(0.5, hi)
        } else {
            1.0f64.clamp(0.5, hi)
        }
    }
}

/// Smallest width σ (px) any Gaussian model may take.
pub const SIGMA_MIN_PX: f64 = 0.3;
/// Smallest background (e⁻/px) allowed under [`Objective::PoissonMle`] (keeps `μ > 0`).
pub const MLE_BACKGROUND_MIN: f64 = 1e-3;
/// Smallest amplitude allowed (intensity units); keeps the position derivatives from vanishing exactly.
pub const AMPLITUDE_MIN: f64 = 1e-10;

/// Shared constraint of the Gaussian models: `sigma ∈ [SIGMA_MIN_PX, 2·max(width, height)]`,
/// `amplitude ≥ AMPLITUDE_MIN`, and `background ≥ MLE_BACKGROUND_MIN` for MLE. NaN stays NaN.
#[inline]
pub(crate) fn constrain_gaussian(
    sigmas: &mut [f64],
    amplitude: &mut f64,
    background: &mut f64,
    width: usize,
    height: usize,
    objective: Objective,
) {
    let sigma_max = 2.0 * width.max(height) as f64;
    for s in sigmas {
        *s = s.clamp(SIGMA_MIN_PX, sigma_max.max(SIGMA_MIN_PX));
    }
    // Comparisons (not f64::max) so that NaN stays NaN and is caught by the fitter.
    if *amplitude < AMPLITUDE_MIN {
        *amplitude = AMPLITUDE_MIN;
    }
    if objective == Objective::PoissonMle && *background < MLE_BACKGROUND_MIN {
        *background = MLE_BACKGROUND_MIN;
    }
}
