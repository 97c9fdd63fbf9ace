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

use std::f64::consts::PI;
use std::sync::Arc;

use ndarray::Array2;
use rayon::prelude::*;
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

use crate::calibrate::psf::{psf_stack, register_size, NEIGHBOUR_PASSES, REGISTER_PAD};
use crate::calibrate::track::start_positions;
use crate::calibrate::Fits;
use crate::localize::detect;

/// Conjugate-gradient steps on the template per round.
pub(super) const CG_ITERATIONS: usize = 12;

/// Rounds of (amplitudes and background, then the template).
pub(super) const ROUNDS: usize = 3;

/// Where one bead's template lands in the frame: the window's integer offset and the phase ramps of its
/// fractional shift.
#[derive(Debug, Clone)]
struct Place {
    /// Frame row and column of the window's first pixel.
    r0: i64,
    c0: i64,
    /// Fractional part of the reference point's position (px, x and y; the tests' reference).
    #[cfg(test)]
    gx: f64,
    #[cfg(test)]
    gy: f64,
    /// `exp(+2πi k g / n)` over the padded patch's frequencies k, for the fractional part g of the
    /// reference point's position along x (columns) and y (rows); the placement uses their conjugates.
    ramp_x: Vec<Complex64>,
    ramp_y: Vec<Complex64>,
}

impl Place {
    fn new((x, y): (f64, f64), origin: (f64, f64), n: usize) -> Self {
        let c0 = (x - origin.1).floor();
        let r0 = (y - origin.0).floor();
        let (gx, gy) = (x - origin.1 - c0, y - origin.0 - r0);
        let ramp = |g: f64| -> Vec<Complex64> {
            (0..n)
                .map(|k| {
                    let f = if k <= n / 2 {
                        k as f64
                    } else {
                        k as f64 - n as f64
                    };
                    Complex64::from_polar(1.0, 2.0 * PI * f * g / n as f64)
                })
                .collect()
        };
        Self {
            r0: r0 as i64,
            c0: c0 as i64,
            #[cfg(test)]
            gx,
            #[cfg(test)]
            gy,
            ramp_x: ramp(gx),
            ramp_y: ramp(gy),
        }
    }

    /// Where row `r` of a `window`-wide window lies in a frame of `(h, w)`: the frame row, the window
    /// columns `cs..ce` inside the frame and the frame column of window column `cs`; `None` if the row is
    /// outside.
    fn span(&self, r: usize, window: usize, (h, w): (usize, usize)) -> Option<Span> {
        let fr = self.r0 + r as i64;
        let cs = (-self.c0).clamp(0, window as i64);
        let ce = (w as i64 - self.c0).clamp(0, window as i64);
        (fr >= 0 && (fr as usize) < h && cs < ce).then_some(Span {
            fr: fr as usize,
            cs: cs as usize,
            ce: ce as usize,
            fcs: (self.c0 + cs) as usize,
        })
    }

    /// Add `a` times the window `win` (`window` × `window`, row-major) into `out` at this place.
    fn add_window(&self, win: &[f64], a: f64, window: usize, out: &mut Array2<f64>) {
        for r in 0..window {
            if let Some(sp) = self.span(r, window, out.dim()) {
                let mut row = out.row_mut(sp.fr);
                for c in sp.cs..sp.ce {
                    row[sp.col(c)] += a * win[r * window + c];
                }
            }
        }
    }
}

/// The part of one window row inside the frame (see [`Place::span`]).
struct Span {
    fr: usize,
    cs: usize,
    ce: usize,
    fcs: usize,
}

impl Span {
    /// Frame column of window column `c` (`cs ≤ c < ce`).
    fn col(&self, c: usize) -> usize {
        self.fcs + (c - self.cs)
    }
}

/// The padded-patch FFTs of the operator with their buffers, allocated once per plane.
///
/// Spectra are kept transposed (`[kx · n + ky]`). Only the window's rows of an embedded patch are
/// non-zero and only the window's rows of a placed patch are kept, so a 2-D transform costs `n + window`
/// one-dimensional FFTs instead of `2n`. Hand-written rather than [`crate::util::fft::fft2_square`]
/// because this runs ~100 times per bead per plane in the CG loop.
struct Ffts {
    n: usize,
    window: usize,
    fwd: Arc<dyn Fft<f64>>,
    inv: Arc<dyn Fft<f64>>,
    scratch: Vec<Complex64>,
    a: Vec<Complex64>,
    b: Vec<Complex64>,
}

impl Ffts {
    fn new(window: usize) -> Self {
        let n = register_size(window);
        let mut planner = FftPlanner::new();
        let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
        let len = fwd
            .get_inplace_scratch_len()
            .max(inv.get_inplace_scratch_len());
        Self {
            n,
            window,
            fwd,
            inv,
            scratch: vec![Complex64::default(); len],
            a: vec![Complex64::default(); n * n],
            b: vec![Complex64::default(); n * n],
        }
    }

    /// The transposed spectrum of a window embedded at the patch's padding, into `dst`, times the column
    /// ramp `ramp_x[kx]` when given (folded into the transposition); `fill(r, row)` writes the window's row
    /// `r` into the zeroed `row` (window wide).
    fn spectrum(
        &mut self,
        fill: impl Fn(usize, &mut [Complex64]),
        ramp_x: Option<&[Complex64]>,
        dst: &mut [Complex64],
    ) {
        let (n, w, pad) = (self.n, self.window, REGISTER_PAD);
        let rows = &mut self.a[pad * n..(pad + w) * n];
        rows.fill(Complex64::default());
        for (r, row) in rows.chunks_exact_mut(n).enumerate() {
            fill(r, &mut row[pad..pad + w]);
        }
        self.fwd.process_with_scratch(rows, &mut self.scratch);
        dst.fill(Complex64::default());
        for (r, row) in rows.chunks_exact(n).enumerate() {
            for (c, &v) in row.iter().enumerate() {
                dst[c * n + pad + r] = ramp_x.map_or(v, |e| v * e[c]);
            }
        }
        self.fwd.process_with_scratch(dst, &mut self.scratch);
    }

    /// The window of the patch whose transposed spectrum is `spec` times the phase ramps (conjugated when
    /// `conj`; `None` for no shift), scaled by `scale / n²`, into `out` (window × window, row-major).
    fn place(
        &mut self,
        spec: &[Complex64],
        ramps: Option<(&[Complex64], &[Complex64], bool)>,
        scale: f64,
        out: &mut [f64],
    ) {
        let (n, w, pad) = (self.n, self.window, REGISTER_PAD);
        // The ramp is separable: the row factor before the inverse over ky, the column factor on the
        // cropped rows only (folded into the transposition).
        let conj = ramps.is_some_and(|r| r.2);
        let phase = |e: Complex64| if conj { e.conj() } else { e };
        match ramps {
            Some((_, ry, _)) => {
                for (col, s) in self.a.chunks_exact_mut(n).zip(spec.chunks_exact(n)) {
                    for ((v, &sv), &ey) in col.iter_mut().zip(s).zip(ry) {
                        *v = sv * phase(ey);
                    }
                }
            }
            None => self.a.copy_from_slice(spec),
        }
        self.inv
            .process_with_scratch(&mut self.a, &mut self.scratch);
        let rows = &mut self.b[..w * n];
        for (y, row) in rows.chunks_exact_mut(n).enumerate() {
            for (kx, v) in row.iter_mut().enumerate() {
                let a = self.a[kx * n + pad + y];
                *v = match ramps {
                    Some((rx, _, _)) => a * phase(rx[kx]),
                    None => a,
                };
            }
        }
        self.inv.process_with_scratch(rows, &mut self.scratch);
        let s = scale / (n * n) as f64;
        for (row, o) in rows.chunks_exact(n).zip(out.chunks_exact_mut(w)) {
            for (v, o) in row[pad..pad + w].iter().zip(o) {
                *o = s * v.re;
            }
        }
    }
}

/// The beads' placements of the operator `A: T ↦ Σ_b a_b P_b T` and its adjoint.
struct Operator {
    places: Vec<Place>,
    window: usize,
    frame: (usize, usize),
    ffts: Ffts,
    /// The template's spectrum and the adjoint's accumulated spectrum (transposed, n × n).
    spec: Vec<Complex64>,
    acc: Vec<Complex64>,
    /// One bead's row ramp times its amplitude (n).
    ramp: Vec<Complex64>,
    /// One placed window (window × window).
    win: Vec<f64>,
}

impl Operator {
    fn new(pos: &[(f64, f64)], window: usize, origin: (f64, f64), frame: (usize, usize)) -> Self {
        let ffts = Ffts::new(window);
        let n = ffts.n;
        Self {
            places: pos.iter().map(|&p| Place::new(p, origin, n)).collect(),
            window,
            frame,
            ffts,
            spec: vec![Complex64::default(); n * n],
            acc: vec![Complex64::default(); n * n],
            ramp: vec![Complex64::default(); n],
            win: vec![0.0; window * window],
        }
    }

    /// Every bead's template `t` shifted to its fractional position (window × window, row-major), into
    /// `patches` (one per bead).
    fn shifted(&mut self, t: &Array2<f64>, patches: &mut [Vec<f64>]) {
        self.ffts.spectrum(template_rows(t), None, &mut self.spec);
        for (p, patch) in self.places.iter().zip(patches.iter_mut()) {
            self.ffts
                .place(&self.spec, Some((&p.ramp_x, &p.ramp_y, true)), 1.0, patch);
        }
    }

    /// `A t` with amplitudes `amp`, added into `out` (frame).
    fn apply(&mut self, t: &Array2<f64>, amp: &[f64], out: &mut Array2<f64>) {
        self.ffts.spectrum(template_rows(t), None, &mut self.spec);
        for (p, &a) in self.places.iter().zip(amp) {
            if !(a.is_finite() && a > 0.0) {
                continue;
            }
            self.ffts.place(
                &self.spec,
                Some((&p.ramp_x, &p.ramp_y, true)),
                a,
                &mut self.win,
            );
            p.add_window(&self.win, 1.0, self.window, out);
        }
    }

    /// `Aᵀ r` with amplitudes `amp` (window × window): the exact adjoint of [`Self::apply`] (the transpose
    /// of "shift by −g, crop" is "embed, shift by +g"; the shifted spectra are summed before one inverse).
    fn adjoint(&mut self, r: &Array2<f64>, amp: &[f64]) -> Array2<f64> {
        let (n, w) = (self.ffts.n, self.window);
        let frame = self.frame;
        self.acc.fill(Complex64::default());
        for (p, &a) in self.places.iter().zip(amp) {
            if !(a.is_finite() && a > 0.0) {
                continue;
            }
            self.ffts.spectrum(
                |rr, row| {
                    if let Some(sp) = p.span(rr, w, frame) {
                        let src = r.row(sp.fr);
                        for c in sp.cs..sp.ce {
                            row[c] = Complex64::new(src[sp.col(c)], 0.0);
                        }
                    }
                },
                Some(&p.ramp_x),
                &mut self.spec,
            );
            for (e, &ry) in self.ramp.iter_mut().zip(&p.ramp_y) {
                *e = ry * a;
            }
            for (acc, s) in self.acc.chunks_exact_mut(n).zip(self.spec.chunks_exact(n)) {
                for ((v, &sv), &e) in acc.iter_mut().zip(s).zip(&self.ramp) {
                    *v += sv * e;
                }
            }
        }
        self.ffts.place(&self.acc, None, 1.0, &mut self.win);
        Array2::from_shape_fn((w, w), |(rr, cc)| self.win[rr * w + cc])
    }
}

/// The row filler of [`Ffts::spectrum`] for a window-sized template.
fn template_rows(t: &Array2<f64>) -> impl Fn(usize, &mut [Complex64]) + '_ {
    move |r, row| {
        for (v, &x) in row.iter_mut().zip(t.row(r)) {
            *v = Complex64::new(x, 0.0);
        }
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
    let pos: Vec<(f64, f64)> = pos
        .iter()
        .copied()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    if pos.is_empty() || !init.iter().all(|v| v.is_finite()) {
        return None;
    }
    let mut op = Operator::new(&pos, window, origin, img.dim());
    let (nb, frame) = (op.places.len(), op.frame);
    let data: Array2<f64> = img.mapv(f64::from);
    let mut t = init.mapv(f64::from);
    let mut amp = vec![f64::NAN; nb];
    let mut bg = f64::from(detect::estimate_background_noise(img.view()).0);
    let mut patches = vec![vec![0.0; window * window]; nb];
    let mut model = Array2::<f64>::zeros(frame);
    let mut q = Array2::<f64>::zeros(frame);
    // The frame model of the current template from its shifted patches and the amplitudes `amp`.
    let model_of =
        |patches: &[Vec<f64>], amp: &[f64], places: &[Place], model: &mut Array2<f64>| {
            model.fill(0.0);
            for ((p, patch), &a) in places.iter().zip(patches).zip(amp) {
                if a.is_finite() && a > 0.0 {
                    p.add_window(patch, a, window, model);
                }
            }
        };
    for _ in 0..ROUNDS {
        // Amplitudes: each bead against the plane without its neighbours' models (one sweep from the
        // current model; the first round starts from every bead alone).
        op.shifted(&t, &mut patches);
        model_of(&patches, &amp, &op.places, &mut model);
        let mut next = vec![f64::NAN; nb];
        for (b, (p, patch)) in op.places.iter().zip(&patches).enumerate() {
            let (mut num, mut den) = (0.0, 0.0);
            let a_own = if amp[b].is_finite() { amp[b] } else { 0.0 };
            for r in 0..window {
                let Some(sp) = p.span(r, window, frame) else {
                    continue;
                };
                let (d, md) = (data.row(sp.fr), model.row(sp.fr));
                for c in sp.cs..sp.ce {
                    let m = patch[r * window + c];
                    let own = d[sp.col(c)] - bg - (md[sp.col(c)] - a_own * m);
                    num += own * m;
                    den += m * m;
                }
            }
            next[b] = if den > 0.0 { num / den } else { f64::NAN };
        }
        amp = next;
        // Background: the residual's robust level.
        model_of(&patches, &amp, &op.places, &mut model);
        let resid: Array2<f32> = (&data - &model).mapv(|v| v as f32);
        bg = f64::from(detect::estimate_background_noise(resid.view()).0);
        // Template: CGLS on ‖data − bg − A t‖² from the current t.
        let mut r = data.mapv(|v| v - bg);
        r -= &model;
        let mut s = op.adjoint(&r, &amp);
        let mut p = s.clone();
        let mut gamma = dot(&s, &s);
        for _ in 0..CG_ITERATIONS {
            if !(gamma.is_finite() && gamma > 0.0) {
                break;
            }
            q.fill(0.0);
            op.apply(&p, &amp, &mut q);
            let qq = dot(&q, &q);
            if !(qq.is_finite() && qq > 0.0) {
                break;
            }
            let alpha = gamma / qq;
            t.scaled_add(alpha, &p);
            r.scaled_add(-alpha, &q);
            s = op.adjoint(&r, &amp);
            let g2 = dot(&s, &s);
            p.zip_mut_with(&s, |pv, &sv| *pv = sv + *pv * (g2 / gamma));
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
    use crate::calibrate::psf::extract_registered;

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
        let pos = [(20.37, 18.81), (27.9, 22.05), (5.2, 40.6), (44.5, 3.0)];
        let mut op = Operator::new(&pos, w, o, (48, 50));
        let amp = [1.0, 2.5, 0.7, 1.3];
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        let x = Array2::from_shape_fn((w, w), |_| rnd());
        let y = Array2::from_shape_fn((48, 50), |_| rnd());
        let mut ax = Array2::<f64>::zeros((48, 50));
        op.apply(&x, &amp, &mut ax);
        let aty = op.adjoint(&y, &amp);
        let lhs = dot(&ax, &y);
        let rhs = dot(&x, &aty);
        assert!(
            (lhs - rhs).abs() < 1e-5 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }

    #[test]
    fn placement_is_the_registrations_fourier_shift() {
        // The operator's placement (one template spectrum, per-bead ramps, cropped inverse) equals the
        // registration's shift of the template to each bead's fractional position.
        let (w, o) = (21, (12.5, 9.5));
        let t = lobes(w, o, 0.3, -0.2);
        let pos = [(20.37, 18.81), (27.0, 22.5), (5.99, 40.01)];
        let mut op = Operator::new(&pos, w, o, (48, 50));
        let mut patches = vec![vec![0.0; w * w]; pos.len()];
        op.shifted(&t, &mut patches);
        let n = register_size(w);
        let mut planner = FftPlanner::new();
        let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
        let t32 = t.mapv(|v| v as f32);
        for (p, patch) in op.places.iter().zip(&patches) {
            let want = extract_registered(&t32, o.1 - p.gx, o.0 - p.gy, w, o, 0.0, (&*fwd, &*inv));
            let err = want
                .iter()
                .zip(patch)
                .fold(0.0f64, |m, (&a, &b)| m.max((f64::from(a) - b).abs()));
            assert!(err < 1e-6, "placement differs by {err}");
        }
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
            let p = Place::new((x, y), o, register_size(w));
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
