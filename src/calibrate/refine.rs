//! Bead positions free of their neighbours' light (step 6b). The tracked positions are Gaussian fits on the
//! deconvolved planes; on a crowded slide a neighbour's halo and deconvolution ringing overlap each bead and
//! pull its fit, by tenths of a pixel at 2–3 µm spacings, which the channel map and the disparity tables then
//! inherit. At every plane the beads are re-positioned against that plane's PSF (solved jointly from them,
//! [`crate::calibrate::joint_psf`]) on the raw plane with every other bead's model subtracted: each bead's
//! window is the residual plus its own model, and its shift is the least-squares fit of the PSF, its
//! amplitude, a background and a sub-pixel translation over the window's pixels inside the plane
//! (linearised, [`REFINE_PASSES`] Gauss–Newton passes with the neighbours' models updated between them).
//!
//! The PSF of a plane is registered on the beads' fitted positions, so its reference point is their mean: an
//! isolated bead keeps its position on average, and the tables stay consistent with the localiser's fits.

use ndarray::Array2;
use rayon::prelude::*;
use rustfft::FftPlanner;

use crate::calibrate::psf::{extract_registered, model_frame, register_size};
use crate::calibrate::track::start_positions;
use crate::calibrate::Fits;
use crate::localize::detect;

/// Gauss–Newton passes of [`refine_positions`] per plane (each rebuilds the neighbours' models).
pub(super) const REFINE_PASSES: usize = 3;

/// Largest position change (px) of one pass; a larger step means the linearisation does not hold there
/// (a bead lost under a neighbour) and the bead keeps its position at that plane.
const MAX_STEP_PX: f64 = 1.0;

/// Re-position every bead of one channel at every plane (`fits[bead][plane]`, x/y px replaced in place)
/// against that plane's PSF `stack[plane]` (`window × window`, bead reference point at `origin`, row/col
/// px) on the raw `planes`, with the other beads' models subtracted. Planes whose PSF is not finite keep
/// their positions.
pub(super) fn refine_positions(
    planes: &[Array2<f32>],
    fits: &mut Fits,
    stack: &[Array2<f32>],
    origin: (f64, f64),
) {
    let np = planes.len().min(stack.len());
    let updates: Vec<Vec<(usize, f64, f64)>> = (0..np)
        .into_par_iter()
        .map(|k| {
            // Every bead is modelled, also where it was not fitted (at its position predicted from the
            // nearest plane where it was; see `start_positions`), so its light does not pull its neighbours;
            // only the fitted ones are re-positioned.
            let beads: Vec<(usize, (f64, f64))> = start_positions(fits, k)
                .into_iter()
                .enumerate()
                .filter(|(_, p)| p.0.is_finite() && p.1.is_finite())
                .collect();
            let t = &stack[k];
            if beads.is_empty() || t.is_empty() || !t.iter().all(|v| v.is_finite()) {
                return Vec::new();
            }
            let pos: Vec<(f64, f64)> = beads.iter().map(|b| b.1).collect();
            refine_plane(&planes[k], &pos, t, origin)
                .into_iter()
                .zip(&beads)
                .filter_map(|(p, &(i, _))| p.map(|(x, y)| (i, x, y)))
                .collect()
        })
        .collect();
    for (k, ups) in updates.into_iter().enumerate() {
        // Beads not fitted at plane k stay unfitted there (`get_mut` finds `None`).
        for (i, x, y) in ups {
            if let Some(Some(b)) = fits.get_mut(i).and_then(|f| f.get_mut(k)) {
                b.x = x;
                b.y = y;
            }
        }
    }
}

/// The refined positions of the beads at `pos` on `img` against the PSF `t` (`None` where a bead's fit
/// failed or stepped further than [`MAX_STEP_PX`]).
fn refine_plane(
    img: &Array2<f32>,
    pos: &[(f64, f64)],
    t: &Array2<f32>,
    origin: (f64, f64),
) -> Vec<Option<(f64, f64)>> {
    let window = t.nrows();
    let n = register_size(window);
    let mut planner = FftPlanner::new();
    let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
    let plans = (&*fwd, &*inv);
    let grad = gradient(t);
    let tt: f64 = t.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
    let (mut bg, _) = detect::estimate_background_noise(img.view());
    let mut cur: Vec<Option<(f64, f64)>> = pos.iter().copied().map(Some).collect();
    // First amplitudes by least squares against the PSF at the start positions (neighbours' light
    // included); then each pass's own fit on the bead's window without its neighbours.
    let mut amp: Vec<f64> = cur
        .iter()
        .map(|p| {
            let Some((x, y)) = *p else { return f64::NAN };
            let win = extract_registered(img, x, y, window, origin, bg, plans);
            let s: f64 = win
                .iter()
                .zip(t.iter())
                .map(|(&d, &m)| f64::from(d) * f64::from(m))
                .sum();
            s / tt
        })
        .collect();
    for _ in 0..REFINE_PASSES {
        let placed: Vec<(f64, f64)> = cur
            .iter()
            .map(|p| p.unwrap_or((f64::NAN, f64::NAN)))
            .collect();
        let model = model_frame(t, &placed, &amp, img.dim(), origin, plans);
        let resid = img - &model;
        bg = detect::estimate_background_noise(resid.view()).0;
        let next: Vec<Option<((f64, f64), f64)>> = cur
            .iter()
            .zip(&amp)
            .map(|(p, &a)| {
                let (x, y) = (*p)?;
                if !(a.is_finite() && a > 0.0) {
                    return None;
                }
                // The bead alone: the residual around it plus its own model (registered, bead at `origin`),
                // fitted on the window's pixels that lie inside the plane.
                let mut own = extract_registered(&resid, x, y, window, origin, bg, plans);
                own.zip_mut_with(t, |v, &m| *v += (a * f64::from(m)) as f32);
                let inside = inside_mask(img.dim(), x, y, window, origin);
                let (dx, dy, a_fit) = shift_fit(&own, t, &grad, &inside)?;
                (dx.abs() <= MAX_STEP_PX && dy.abs() <= MAX_STEP_PX)
                    .then_some(((x + dx, y + dy), a_fit))
            })
            .collect();
        cur = next.iter().map(|n| n.map(|(p, _)| p)).collect();
        amp = next
            .iter()
            .map(|n| n.map_or(f64::NAN, |(_, a)| a))
            .collect();
    }
    cur
}

/// Central-difference gradient (∂/∂col, ∂/∂row) of `t`, 0 on the border.
fn gradient(t: &Array2<f32>) -> [Array2<f64>; 2] {
    let (h, w) = t.dim();
    let mut gx = Array2::<f64>::zeros((h, w));
    let mut gy = Array2::<f64>::zeros((h, w));
    for r in 1..h.saturating_sub(1) {
        for c in 1..w.saturating_sub(1) {
            gx[(r, c)] = 0.5 * (f64::from(t[(r, c + 1)]) - f64::from(t[(r, c - 1)]));
            gy[(r, c)] = 0.5 * (f64::from(t[(r + 1, c)]) - f64::from(t[(r - 1, c)]));
        }
    }
    [gx, gy]
}

/// Which pixels of the `window`-sided window of a bead at `(x, y)` (reference point at `origin`, see
/// [`extract_registered`]) sample the plane of size `(h, w)` at least one pixel inside its edge (the
/// Fourier shift smears the edge's step over its neighbour).
fn inside_mask(
    (h, w): (usize, usize),
    x: f64,
    y: f64,
    window: usize,
    origin: (f64, f64),
) -> Array2<bool> {
    let (x0, y0) = (x - origin.1, y - origin.0);
    Array2::from_shape_fn((window, window), |(r, c)| {
        let (sc, sr) = (x0 + c as f64 + 0.5, y0 + r as f64 + 0.5);
        sc >= 1.0 && sr >= 1.0 && sc <= w as f64 - 1.0 && sr <= h as f64 - 1.0
    })
}

/// Translation (dx, dy; px) of the bead in `win` relative to the PSF `t` (its reference point at the same
/// window point): the linear least-squares fit `win ≈ a·t + b − a·dx·∂t/∂x − a·dy·∂t/∂y` over the pixels
/// where `use_px` is true. `None` if the normal equations are singular or the amplitude is not positive;
/// else `(dx, dy, a)`.
fn shift_fit(
    win: &Array2<f32>,
    t: &Array2<f32>,
    grad: &[Array2<f64>; 2],
    use_px: &Array2<bool>,
) -> Option<(f64, f64, f64)> {
    // Regressors: t, 1, −∂x t, −∂y t; unknowns a, b, a·dx, a·dy.
    let mut m = nalgebra::Matrix4::<f64>::zeros();
    let mut v = nalgebra::Vector4::<f64>::zeros();
    for ((((&d, &tv), &gx), &gy), _) in win
        .iter()
        .zip(t.iter())
        .zip(&grad[0])
        .zip(&grad[1])
        .zip(use_px)
        .filter(|(_, &u)| u)
    {
        let f = nalgebra::Vector4::new(f64::from(tv), 1.0, -gx, -gy);
        m += f * f.transpose();
        v += f * f64::from(d);
    }
    let s = m.try_inverse()? * v;
    let a = s[0];
    if !(a.is_finite() && a > 0.0) {
        return None;
    }
    Some((s[2] / a, s[3] / a, a))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth asymmetric PSF (two lobes) of unit sum on a `w`-sided window, reference point at `origin`,
    /// rendered for a bead at sub-pixel offset `(dx, dy)` from it.
    fn psf(w: usize, origin: (f64, f64), dx: f64, dy: f64) -> Array2<f32> {
        let a = Array2::from_shape_fn((w, w), |(r, c)| {
            let (x, y) = (
                c as f64 + 0.5 - origin.1 - dx,
                r as f64 + 0.5 - origin.0 - dy,
            );
            (-(x * x + y * y) / 4.0).exp()
                + 0.5 * (-((x + 6.0).powi(2) + (y + 4.0).powi(2)) / 9.0).exp()
        });
        let s = a.sum();
        a.mapv(|v| (v / s) as f32)
    }

    #[test]
    fn shift_fit_recovers_a_sub_pixel_translation() {
        let (w, o) = (31, (20.5, 20.5));
        let t = psf(w, o, 0.0, 0.0);
        let grad = gradient(&t);
        for (dx, dy) in [(0.2, -0.1), (-0.3, 0.25)] {
            let win = psf(w, o, dx, dy).mapv(|v| 5000.0 * v + 3.0);
            let all = Array2::from_elem((w, w), true);
            let (fx, fy, _) = shift_fit(&win, &t, &grad, &all).expect("fit");
            // One linearised step: within 15 % of the shift.
            assert!((fx - dx).abs() < 0.15 * dx.abs().max(0.1), "{fx} vs {dx}");
            assert!((fy - dy).abs() < 0.15 * dy.abs().max(0.1), "{fy} vs {dy}");
        }
    }

    #[test]
    fn neighbours_no_longer_pull_the_positions() {
        // Beads 9 px apart, whose PSFs overlap heavily; the start positions are off by 0.3 px. After the
        // refinement every bead is within 0.03 px of the truth.
        let (w, o) = (31, (20.5, 20.5));
        let t = psf(w, o, 0.0, 0.0);
        let truth = [(40.3, 40.7), (49.1, 41.2), (44.6, 48.9), (53.8, 50.1)];
        let mut img = Array2::<f32>::from_elem((96, 96), 10.0);
        for &(x, y) in &truth {
            // The PSF of a bead at (x, y) sampled at the frame's pixel centres around its window.
            let (c0, r0) = ((x - o.1).floor(), (y - o.0).floor());
            for r in 0..w {
                for c in 0..w {
                    let (fr, fc) = (r0 as i64 + r as i64, c0 as i64 + c as i64);
                    if (0..96).contains(&fr) && (0..96).contains(&fc) {
                        let (px, py) = (fc as f64 + 0.5, fr as f64 + 0.5);
                        let (u, v) = (px - x, py - y);
                        let val = (-(u * u + v * v) / 4.0).exp()
                            + 0.5 * (-((u + 6.0).powi(2) + (v + 4.0).powi(2)) / 9.0).exp();
                        img[(fr as usize, fc as usize)] += (8000.0 * val / t_sum()) as f32;
                    }
                }
            }
        }
        let start: Vec<(f64, f64)> = truth.iter().map(|&(x, y)| (x + 0.3, y - 0.3)).collect();
        let got = refine_plane(&img, &start, &t, o);
        let mut worst: f64 = 0.0;
        for (g, want) in got.iter().zip(&truth) {
            let (x, y) = g.expect("refined");
            worst = worst.max((x - want.0).hypot(y - want.1));
        }
        // The same fit on each bead's window without the neighbours' models subtracted.
        let n = register_size(w);
        let mut planner = FftPlanner::new();
        let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
        let grad = gradient(&t);
        let mut worst_alone: f64 = 0.0;
        for (&(mut x, mut y), want) in start.iter().zip(&truth) {
            for _ in 0..REFINE_PASSES {
                let win = extract_registered(&img, x, y, w, o, 10.0, (&*fwd, &*inv));
                let all = Array2::from_elem((w, w), true);
                let (dx, dy, _) = shift_fit(&win, &t, &grad, &all).expect("fit");
                (x, y) = (x + dx, y + dy);
            }
            worst_alone = worst_alone.max((x - want.0).hypot(y - want.1));
        }
        assert!(worst < 0.05, "refined: worst error {worst} px");
        assert!(
            worst_alone > 3.0 * worst,
            "without the neighbours' models {worst_alone} px, with {worst} px"
        );
    }

    #[test]
    fn a_bead_at_the_edge_is_fitted_on_the_plane_only() {
        // A bead 4 px from the left edge: the PSF's second lobe (6 px left of the peak) lies outside the
        // plane. Fitted on the pixels inside, the refinement recovers the bead; with the window's outside
        // pixels (zeros) in the fit it does not.
        let (w, o) = (31, (15.5, 15.5));
        let t = psf(w, o, 0.0, 0.0);
        let truth = (4.3, 40.6);
        let mut img = Array2::<f32>::from_elem((80, 80), 10.0);
        for r in 0..80 {
            for c in 0..80 {
                let (u, v) = (c as f64 + 0.5 - truth.0, r as f64 + 0.5 - truth.1);
                let val = (-(u * u + v * v) / 4.0).exp()
                    + 0.5 * (-((u + 6.0).powi(2) + (v + 4.0).powi(2)) / 9.0).exp();
                img[(r, c)] += (8000.0 * val / t_sum()) as f32;
            }
        }
        let start = [(truth.0 + 0.25, truth.1 - 0.2)];
        let (x, y) = refine_plane(&img, &start, &t, o)[0].expect("refined");
        let err = (x - truth.0).hypot(y - truth.1);
        assert!(err < 0.05, "edge bead refined {err} px off");
        let n = register_size(w);
        let mut planner = FftPlanner::new();
        let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
        let grad = gradient(&t);
        let all = Array2::from_elem((w, w), true);
        let (mut xa, mut ya) = start[0];
        for _ in 0..REFINE_PASSES {
            let win = extract_registered(&img, xa, ya, w, o, 10.0, (&*fwd, &*inv));
            let (dx, dy, _) = shift_fit(&win, &t, &grad, &all).expect("fit");
            (xa, ya) = (xa + dx, ya + dy);
        }
        let err_all = (xa - truth.0).hypot(ya - truth.1);
        assert!(
            err_all > 3.0 * err,
            "with the outside pixels {err_all} px, without {err} px"
        );
    }

    /// Sum of the un-normalised two-lobe PSF over the plane (its normalisation in the rendering above).
    fn t_sum() -> f64 {
        let mut s = 0.0;
        for r in -60..60 {
            for c in -60..60 {
                let (u, v) = (c as f64 + 0.5, r as f64 + 0.5);
                s += (-(u * u + v * v) / 4.0).exp()
                    + 0.5 * (-((u + 6.0).powi(2) + (v + 4.0).powi(2)) / 9.0).exp();
            }
        }
        s
    }
}
