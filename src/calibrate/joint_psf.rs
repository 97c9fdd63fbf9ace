//! The PSF of a plane by joint least squares over every bead's image (the template the beads are
//! re-positioned against, step 6b).
//!
//! On a crowded slide every bead's window holds several neighbours' PSFs. Averaging bead windows with the
//! neighbours' models subtracted ([`crate::calibrate::psf::average_psf`]) is a Jacobi iteration of the
//! least-squares problem below, and Jacobi diverges when the windows overlap much (the low spatial
//! frequencies of the template are counted once per overlapping neighbour), so its corrections cannot be
//! iterated to convergence. Here the template `T` (window × window, bead reference point at `origin`) solves
//!
//! `min_T ‖ img − bg − Σ_b a_b · P_b T ‖²`
//!
//! over the whole plane, with `P_b` placing the template at bead `b`'s position (the registration's exact
//! Fourier sub-pixel shift, [`model_frame`]'s placement), by conjugate gradients on the normal equations
//! (CGLS, [`CG_ITERATIONS`] steps from the averaged template, which also regularises the nearly unobserved
//! components), alternated [`ROUNDS`] times with the amplitudes `a_b` (least squares, each bead against
//! the plane without its neighbours' models) and the background `bg` (robust level of the residual).

use ndarray::Array2;
use rayon::prelude::*;
use rustfft::FftPlanner;

use crate::calibrate::psf::{
    extract_registered, psf_stack, register_size, Plans, NEIGHBOUR_PASSES,
};
use crate::calibrate::track::start_positions;
use crate::calibrate::Fits;
use crate::localize::detect;

/// Conjugate-gradient steps on the template per round.
pub(super) const CG_ITERATIONS: usize = 12;

/// Rounds of (amplitudes and background, then the template).
pub(super) const ROUNDS: usize = 3;

/// Where one bead's template lands in the frame: the window's integer offset and the fractional shift.
#[derive(Debug, Clone, Copy)]
struct Place {
    /// Frame row and column of the window's first pixel.
    r0: i64,
    c0: i64,
    /// Fractional part of the reference point's position (px, x and y).
    gx: f64,
    gy: f64,
}

impl Place {
    fn new((x, y): (f64, f64), origin: (f64, f64)) -> Self {
        let c0 = (x - origin.1).floor();
        let r0 = (y - origin.0).floor();
        Self {
            r0: r0 as i64,
            c0: c0 as i64,
            gx: x - origin.1 - c0,
            gy: y - origin.0 - r0,
        }
    }
}

/// The beads' placements and the FFT plans of the operator `A: T ↦ Σ_b a_b P_b T` and its adjoint.
struct Operator<'a> {
    places: Vec<Place>,
    window: usize,
    origin: (f64, f64),
    frame: (usize, usize),
    plans: Plans<'a>,
}

impl Operator<'_> {
    /// Bead `b`'s template shifted to its fractional position (window × window).
    fn shifted(&self, t: &Array2<f32>, p: &Place) -> Array2<f32> {
        let o = self.origin;
        extract_registered(t, o.1 - p.gx, o.0 - p.gy, self.window, o, 0.0, self.plans)
    }

    /// `A t` with amplitudes `amp`, added into `out` (frame).
    fn apply(&self, t: &Array2<f32>, amp: &[f64], out: &mut Array2<f64>) {
        let (h, w) = self.frame;
        for (p, &a) in self.places.iter().zip(amp) {
            if !(a.is_finite() && a > 0.0) {
                continue;
            }
            let patch = self.shifted(t, p);
            for ((r, c), &v) in patch.indexed_iter() {
                let (fr, fc) = (p.r0 + r as i64, p.c0 + c as i64);
                if fr >= 0 && fc >= 0 && (fr as usize) < h && (fc as usize) < w {
                    out[(fr as usize, fc as usize)] += a * f64::from(v);
                }
            }
        }
    }

    /// `Aᵀ r` with amplitudes `amp` (window × window): the exact adjoint of [`Self::apply`].
    fn adjoint(&self, r: &Array2<f64>, amp: &[f64]) -> Array2<f64> {
        let (h, w) = self.frame;
        let n = self.window;
        let mut out = Array2::<f64>::zeros((n, n));
        let mut win = Array2::<f32>::zeros((n, n));
        for (p, &a) in self.places.iter().zip(amp) {
            if !(a.is_finite() && a > 0.0) {
                continue;
            }
            for ((rr, cc), v) in win.indexed_iter_mut() {
                let (fr, fc) = (p.r0 + rr as i64, p.c0 + cc as i64);
                *v = if fr >= 0 && fc >= 0 && (fr as usize) < h && (fc as usize) < w {
                    r[(fr as usize, fc as usize)] as f32
                } else {
                    0.0
                };
            }
            // The transpose of "shift by −g, crop" is "embed, shift by +g".
            let o = self.origin;
            let back = extract_registered(&win, o.1 + p.gx, o.0 + p.gy, n, o, 0.0, self.plans);
            out.zip_mut_with(&back, |s, &v| *s += a * f64::from(v));
        }
        out
    }
}

fn dot(a: &Array2<f64>, b: &Array2<f64>) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The PSF of plane `img` (photoelectrons) from the beads at `pos` (px), starting from `init` (window ×
/// window, reference point at `origin`, row/col px): unit sum, or `None` without a usable bead or when the
/// solution is not finite with a positive sum.
pub(super) fn joint_psf(
    img: &Array2<f32>,
    pos: &[(f64, f64)],
    init: &Array2<f32>,
    origin: (f64, f64),
) -> Option<Array2<f32>> {
    let window = init.nrows();
    let n = register_size(window);
    let mut planner = FftPlanner::new();
    let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
    let places: Vec<Place> = pos
        .iter()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .map(|&p| Place::new(p, origin))
        .collect();
    if places.is_empty() || !init.iter().all(|v| v.is_finite()) {
        return None;
    }
    let op = Operator {
        places,
        window,
        origin,
        frame: img.dim(),
        plans: (&*fwd, &*inv),
    };
    let nb = op.places.len();
    let data: Array2<f64> = img.mapv(f64::from);
    let mut t = init.mapv(f64::from);
    let mut amp = vec![f64::NAN; nb];
    let mut bg = f64::from(detect::estimate_background_noise(img.view()).0);
    for _ in 0..ROUNDS {
        // Amplitudes: each bead against the plane without its neighbours' models (one sweep from the
        // current model; the first round starts from every bead alone).
        let t32 = t.mapv(|v| v as f32);
        let mut model = Array2::<f64>::zeros(op.frame);
        op.apply(&t32, &amp, &mut model);
        let shifted: Vec<Array2<f64>> = op
            .places
            .iter()
            .map(|p| op.shifted(&t32, p).mapv(f64::from))
            .collect();
        let mut next = vec![f64::NAN; nb];
        for (b, (p, s)) in op.places.iter().zip(&shifted).enumerate() {
            let (mut num, mut den) = (0.0, 0.0);
            let a_own = if amp[b].is_finite() { amp[b] } else { 0.0 };
            for ((r, c), &m) in s.indexed_iter() {
                let (fr, fc) = (p.r0 + r as i64, p.c0 + c as i64);
                if fr < 0 || fc < 0 || fr as usize >= op.frame.0 || fc as usize >= op.frame.1 {
                    continue;
                }
                let (fr, fc) = (fr as usize, fc as usize);
                let own = data[(fr, fc)] - bg - (model[(fr, fc)] - a_own * m);
                num += own * m;
                den += m * m;
            }
            next[b] = if den > 0.0 { num / den } else { f64::NAN };
        }
        amp = next;
        // Background: the residual's robust level.
        let mut model = Array2::<f64>::zeros(op.frame);
        op.apply(&t32, &amp, &mut model);
        let resid: Array2<f32> = (&data - &model).mapv(|v| v as f32);
        bg = f64::from(detect::estimate_background_noise(resid.view()).0);
        // Template: CGLS on ‖data − bg − A t‖² from the current t.
        let rhs = data.mapv(|v| v - bg);
        let mut r = &rhs - &model;
        let mut s = op.adjoint(&r, &amp);
        let mut p = s.clone();
        let mut gamma = dot(&s, &s);
        for _ in 0..CG_ITERATIONS {
            if !(gamma.is_finite() && gamma > 0.0) {
                break;
            }
            let mut q = Array2::<f64>::zeros(op.frame);
            op.apply(&p.mapv(|v| v as f32), &amp, &mut q);
            let qq = dot(&q, &q);
            if !(qq.is_finite() && qq > 0.0) {
                break;
            }
            let alpha = gamma / qq;
            t.scaled_add(alpha, &p);
            r.scaled_add(-alpha, &q);
            s = op.adjoint(&r, &amp);
            let g2 = dot(&s, &s);
            p = &s + &(p * (g2 / gamma));
            gamma = g2;
        }
        // Unit sum; the amplitudes carry the scale.
        let sum = t.sum();
        if !(sum.is_finite() && sum > 0.0) {
            return None;
        }
        t.mapv_inplace(|v| v / sum);
        amp.iter_mut().for_each(|a| *a *= sum);
    }
    Some(t.mapv(|v| v as f32))
}

/// [`joint_psf`] of every plane of one channel from its beads (`fits[bead][plane]`; a bead not fitted at a
/// plane at its position predicted from the nearest plane where it was, so that its light is modelled too),
/// starting from `init[plane]`; planes without a usable bead or start keep `init`.
pub(super) fn joint_psf_stack(
    planes: &[Array2<f32>],
    fits: &Fits,
    init: &[Array2<f32>],
    origin: (f64, f64),
) -> Vec<Array2<f32>> {
    (0..planes.len().min(init.len()))
        .into_par_iter()
        .map(|k| {
            let pos = start_positions(fits, k);
            joint_psf(&planes[k], &pos, &init[k], origin).unwrap_or_else(|| init[k].clone())
        })
        .collect()
}

/// The PSF of every plane of one channel in `window × window` windows (origin `origin`): the averaged stack
/// ([`psf_stack`], [`NEIGHBOUR_PASSES`]) refined by [`joint_psf_stack`].
pub(super) fn clean_stack(
    planes: &[Array2<f32>],
    fits: &Fits,
    window: usize,
    origin: (f64, f64),
) -> Vec<Array2<f32>> {
    let start = psf_stack(planes, fits, window, origin, NEIGHBOUR_PASSES);
    joint_psf_stack(planes, fits, &start, origin)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lobes(w: usize, origin: (f64, f64), dx: f64, dy: f64) -> Array2<f64> {
        Array2::from_shape_fn((w, w), |(r, c)| {
            let (x, y) = (
                c as f64 + 0.5 - origin.1 - dx,
                r as f64 + 0.5 - origin.0 - dy,
            );
            (-(x * x + y * y) / 4.0).exp()
                + 0.5 * (-((x + 6.0).powi(2) + (y + 4.0).powi(2)) / 9.0).exp()
        })
    }

    #[test]
    fn adjoint_is_the_transpose_of_the_placement() {
        let (w, o) = (21, (12.5, 9.5));
        let n = register_size(w);
        let mut planner = FftPlanner::new();
        let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
        let pos = [(20.37, 18.81), (27.9, 22.05), (5.2, 40.6), (44.5, 3.0)];
        let op = Operator {
            places: pos.iter().map(|&p| Place::new(p, o)).collect(),
            window: w,
            origin: o,
            frame: (48, 50),
            plans: (&*fwd, &*inv),
        };
        let amp = [1.0, 2.5, 0.7, 1.3];
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        let x = Array2::from_shape_fn((w, w), |_| rnd() as f32);
        let y = Array2::from_shape_fn((48, 50), |_| rnd());
        let mut ax = Array2::<f64>::zeros((48, 50));
        op.apply(&x, &amp, &mut ax);
        let aty = op.adjoint(&y, &amp);
        let lhs = dot(&ax, &y);
        let rhs = dot(&x.mapv(f64::from), &aty);
        assert!(
            (lhs - rhs).abs() < 1e-5 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }

    #[test]
    fn overlapping_beads_give_the_clean_psf() {
        // Six beads 7–10 px apart whose two-lobe PSFs overlap heavily; the start is the PSF blurred with its
        // neighbours (their average window). The joint solution is within 2 % (rms, of the peak) of the
        // true PSF; the start is several times further off.
        let (w, o) = (31, (15.5, 15.5));
        let truth_pos = [
            (40.3, 40.7),
            (48.1, 41.2),
            (44.6, 48.9),
            (52.8, 50.1),
            (36.2, 49.5),
            (45.0, 33.4),
        ];
        let mut img = Array2::<f32>::from_elem((96, 96), 10.0);
        let t_true = {
            let a = lobes(w, o, 0.0, 0.0);
            let s = a.sum();
            a / s
        };
        for &(x, y) in &truth_pos {
            let p = Place::new((x, y), o);
            let patch = lobes(w, o, p.gx, p.gy);
            let s: f64 = lobes(w, o, 0.0, 0.0).sum();
            for ((r, c), &v) in patch.indexed_iter() {
                let (fr, fc) = (p.r0 + r as i64, p.c0 + c as i64);
                if (0..96).contains(&fr) && (0..96).contains(&fc) {
                    img[(fr as usize, fc as usize)] += (20000.0 * v / s) as f32;
                }
            }
        }
        // The start: the plain average of the registered windows (neighbours' light included).
        let n = register_size(w);
        let mut planner = FftPlanner::new();
        let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
        let mut init = Array2::<f32>::zeros((w, w));
        for &(x, y) in &truth_pos {
            init = init + extract_registered(&img, x, y, w, o, 10.0, (&*fwd, &*inv));
        }
        let s = init.sum();
        init.mapv_inplace(|v| v / s);
        let err = |t: &Array2<f32>| {
            let peak = t_true.iter().fold(0.0f64, |a, &v| a.max(v));
            (t.iter()
                .zip(&t_true)
                .map(|(&a, &b)| (f64::from(a) - b).powi(2))
                .sum::<f64>()
                / (w * w) as f64)
                .sqrt()
                / peak
        };
        let got = joint_psf(&img, &truth_pos, &init, o).expect("psf");
        let (e0, e1) = (err(&init), err(&got));
        assert!(e1 < 0.02, "joint PSF error {e1} (start {e0})");
        assert!(e0 > 4.0 * e1, "start {e0}, joint {e1}");
    }
}
