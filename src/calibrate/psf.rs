//! The empirical PSF (step 3 and the PSF stacks of step 6): bead windows registered sub-pixel by a Fourier
//! shift, a trimmed mean over the beads, unit sum, then [`NEIGHBOUR_PASSES`] corrections that remove the
//! neighbours' light from every bead's window; and the spline PSF model built from the stacks.

use std::f64::consts::PI;
use std::sync::Arc;

use ndarray::Array2;
use rayon::prelude::*;
use rustfft::num_complex::Complex64;
use rustfft::FftPlanner;

use crate::calibrate::{Fits, PsfStacks};
use crate::instrument::psf::fast_size;
use crate::localize::detect;
use crate::profile::spline::{self, SplineModel};
use crate::util::fft::fft2_square;

/// Padding (px) of the patch that is Fourier-shifted when registering bead windows.
pub(super) const REGISTER_PAD: usize = 4;

/// Neighbour-correction passes of `average_psf` (0 = plain trimmed mean with a border-ring background).
pub const NEIGHBOUR_PASSES: usize = 2;

/// Per-pixel trimmed mean (central 50 %, all values for fewer than 4 windows) of `wins`.
fn trimmed_mean(wins: &[Array2<f32>], window: usize) -> Array2<f32> {
    let n = wins.len();
    let mut out = Array2::<f32>::zeros((window, window));
    let mut vals = vec![0.0f32; n];
    let (lo, hi) = if n >= 4 { (n / 4, n - n / 4) } else { (0, n) };
    for r in 0..window {
        for c in 0..window {
            for (v, w) in vals.iter_mut().zip(wins) {
                *v = w[(r, c)];
            }
            vals.sort_by(|a, b| a.total_cmp(b));
            let sl = &vals[lo..hi];
            out[(r, c)] = sl.iter().sum::<f32>() / sl.len() as f32;
        }
    }
    out
}

/// Empirical PSF of one plane: sub-pixel registered bead windows (the bead's reference point lands at
/// `origin`, row/col px), trimmed mean, unit sum, refined by `passes` neighbour corrections
/// ([`NEIGHBOUR_PASSES`] for the PSFs the profile stores):
/// every bead's image is modelled with the current PSF (its amplitude by least squares), the model frame is
/// subtracted, the background is the residual frame's robust level, and each bead's window is rebuilt from
/// the residual plus its own model — so the neighbours' light inside the window (beads are typically closer
/// than the cubic PSF's extent) and the pedestal their tails put on a border-ring estimate do not enter the
/// PSF. `None` without a usable bead.
pub(super) fn average_psf(
    img: &Array2<f32>,
    pos: &[(f64, f64)],
    window: usize,
    origin: (f64, f64),
    passes: usize,
) -> Option<Array2<f32>> {
    let (frame_bg, _) = detect::estimate_background_noise(img.view());
    let n = register_size(window);
    let mut planner = FftPlanner::new();
    let (fwd, inv) = (planner.plan_fft_forward(n), planner.plan_fft_inverse(n));
    let plans = (&*fwd, &*inv);
    let pos: Vec<(f64, f64)> = pos
        .iter()
        .copied()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let wins: Vec<Array2<f32>> = pos
        .iter()
        .map(|&(x, y)| extract_registered(img, x, y, window, origin, 0.0, plans))
        .collect();
    if wins.is_empty() {
        return None;
    }
    let mut out = trimmed_mean(&wins, window);
    // First background: the border ring of the average (holds the PSF's own tails and neighbours'), or the
    // frame's robust level when lower.
    let mut ring: Vec<f32> = Vec::with_capacity(4 * window);
    for i in 0..window {
        ring.extend([
            out[(0, i)],
            out[(window - 1, i)],
            out[(i, 0)],
            out[(i, window - 1)],
        ]);
    }
    ring.sort_by(|a, b| a.total_cmp(b));
    let mut bg = ring[ring.len() / 2].min(frame_bg);
    out.mapv_inplace(|v| v - bg);
    if !normalise(&mut out) {
        return None;
    }
    let (h, w) = img.dim();
    for _ in 0..passes {
        // Amplitudes by least squares against the current PSF.
        let pp: f64 = out.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
        let amp: Vec<f64> = wins
            .iter()
            .map(|win| {
                let s: f64 = win
                    .iter()
                    .zip(out.iter())
                    .map(|(&d, &m)| (f64::from(d) - f64::from(bg)) * f64::from(m))
                    .sum();
                s / pp
            })
            .collect();
        let model = model_frame(&out, &pos, &amp, (h, w), origin, plans);
        let resid = img - &model;
        bg = detect::estimate_background_noise(resid.view()).0;
        // Each bead's window without its neighbours: residual + its own model, normalised by its amplitude.
        let cleaned: Vec<Array2<f32>> = pos
            .iter()
            .zip(&amp)
            .filter(|(_, &a)| a.is_finite() && a > 0.0)
            .map(|(&(x, y), &a)| {
                let mut r = extract_registered(&resid, x, y, window, origin, bg, plans);
                r.mapv_inplace(|v| (f64::from(v) / a) as f32);
                r + &out
            })
            .collect();
        if cleaned.is_empty() {
            break;
        }
        let mut next = trimmed_mean(&cleaned, window);
        if !normalise(&mut next) {
            break;
        }
        out = next;
    }
    Some(out)
}

/// The frame (`h × w`) of every bead's image: `template` (bead reference point at window point `origin`)
/// times its amplitude placed at its position, sub-pixel by the same Fourier shift as the registration;
/// beads without a finite positive amplitude are left out.
pub(super) fn model_frame(
    template: &Array2<f32>,
    pos: &[(f64, f64)],
    amp: &[f64],
    (h, w): (usize, usize),
    origin: (f64, f64),
    plans: Plans<'_>,
) -> Array2<f32> {
    let window = template.nrows();
    let mut model = Array2::<f32>::zeros((h, w));
    for (&(x, y), &a) in pos.iter().zip(amp) {
        if !(a.is_finite() && a > 0.0) {
            continue;
        }
        let c0 = (x - origin.1).floor();
        let r0 = (y - origin.0).floor();
        let (gx, gy) = (x - origin.1 - c0, y - origin.0 - r0);
        let patch = extract_registered(
            template,
            origin.1 - gx,
            origin.0 - gy,
            window,
            origin,
            0.0,
            plans,
        );
        for r in 0..window {
            let fr = r0 as i64 + r as i64;
            if fr < 0 || fr >= h as i64 {
                continue;
            }
            for c in 0..window {
                let fc = c0 as i64 + c as i64;
                if fc >= 0 && fc < w as i64 {
                    model[(fr as usize, fc as usize)] += (a * f64::from(patch[(r, c)])) as f32;
                }
            }
        }
    }
    model
}

/// The forward and inverse FFT plans of the registration's padded patch.
pub(super) type Plans<'a> = (&'a dyn rustfft::Fft<f64>, &'a dyn rustfft::Fft<f64>);

/// The padded patch side of the registration of `window`-sided windows (the FFT plans' length).
pub(super) fn register_size(window: usize) -> usize {
    fast_size(window + 2 * REGISTER_PAD)
}

/// Scale `a` to unit sum; false if its sum is not finite and positive.
fn normalise(a: &mut Array2<f32>) -> bool {
    let sum: f32 = a.iter().sum();
    if !(sum.is_finite() && sum > 0.0) {
        return false;
    }
    a.mapv_inplace(|v| v / sum);
    true
}

/// A `window × window` patch of `img − bg` in which image point `(x, y)` (px, centre convention) sits at window
/// point `origin` (row, col); the fractional shift is applied exactly with a Fourier phase ramp on a padded
/// patch. Pixels outside the image are 0.
pub(super) fn extract_registered(
    img: &Array2<f32>,
    x: f64,
    y: f64,
    window: usize,
    origin: (f64, f64),
    bg: f32,
    plans: Plans<'_>,
) -> Array2<f32> {
    let pad = REGISTER_PAD;
    let n = fast_size(window + 2 * pad);
    // Window pixel (r, c) samples the image at (x − ox + c + 0.5, y − oy + r + 0.5).
    let x0 = x - origin.1;
    let y0 = y - origin.0;
    let (ix, iy) = (x0.floor(), y0.floor());
    let (fx, fy) = (x0 - ix, y0 - iy);
    let (h, w) = img.dim();
    let mut buf = vec![Complex64::default(); n * n];
    for r in 0..n {
        for c in 0..n {
            let sr = iy as i64 + r as i64 - pad as i64;
            let sc = ix as i64 + c as i64 - pad as i64;
            if sr >= 0 && sc >= 0 && (sr as usize) < h && (sc as usize) < w {
                buf[r * n + c] = Complex64::new((img[(sr as usize, sc as usize)] - bg) as f64, 0.0);
            }
        }
    }
    let (fwd, inv) = plans;
    fft2_square(&mut buf, n, fwd);
    // Sample at +f: multiply by exp(+2πi f·δ), separable into a column and a row factor (n + n complex
    // exponentials instead of n², which dominated the calibration's time at 159 px windows).
    let freq = |k: usize| {
        if k <= n / 2 {
            k as f64
        } else {
            k as f64 - n as f64
        }
    };
    let ramp_x: Vec<Complex64> = (0..n)
        .map(|c| Complex64::from_polar(1.0 / (n * n) as f64, 2.0 * PI * freq(c) * fx / n as f64))
        .collect();
    let ramp_y: Vec<Complex64> = (0..n)
        .map(|r| Complex64::from_polar(1.0, 2.0 * PI * freq(r) * fy / n as f64))
        .collect();
    for (row, ey) in buf.chunks_exact_mut(n).zip(&ramp_y) {
        for (v, ex) in row.iter_mut().zip(&ramp_x) {
            *v *= ex * ey;
        }
    }
    fft2_square(&mut buf, n, inv);
    Array2::from_shape_fn((window, window), |(r, c)| {
        buf[(r + pad) * n + c + pad].re as f32
    })
}

/// The PSF of one channel at every plane: the beads fitted there (`fits`, per bead per plane) averaged in
/// `window × window` windows with origin `origin` (row, col px), `passes` neighbour corrections each (see
/// [`average_psf`]); NaN where a plane has no usable bead.
pub(super) fn psf_stack(
    planes: &[Array2<f32>],
    fits: &Fits,
    window: usize,
    origin: (f64, f64),
    passes: usize,
) -> Vec<Array2<f32>> {
    (0..planes.len())
        .into_par_iter()
        .map(|k| {
            let pos: Vec<(f64, f64)> = fits
                .iter()
                .filter_map(|f| f[k].map(|b| (b.x, b.y)))
                .collect();
            average_psf(&planes[k], &pos, window, origin, passes)
                .unwrap_or_else(|| Array2::<f32>::from_elem((window, window), f32::NAN))
        })
        .collect()
}

/// Spline PSF model of both channels (for the joint MLE) from `stacks` (origins `origins`) or, when
/// `spline_window` is larger than their `window`, from stacks of that side built here with origins
/// `spline_origins` (`(side, origins)`); the photon split is
/// measured on the beads as the raw window sums of the same bead in both channels at the planes within
/// ±1 µm of the nominal focus plane `k_f`; `energy[c][k]` is the fraction of an emitter's light inside the
/// spline's window at plane `k` (each plane's sum). `None` if the stacks cannot be interpolated.
#[allow(clippy::too_many_arguments)]
pub(super) fn spline_model(
    chans: &[Vec<Array2<f32>>],
    fits: &[Fits; 2],
    z: &[f64],
    k_f: usize,
    stacks: &PsfStacks,
    (window, origins): (usize, [(f64, f64); 2]),
    (spline_window, spline_origins): (usize, [(f64, f64); 2]),
    energy: &[Vec<f64>; 2],
) -> Option<Arc<SplineModel>> {
    let np = z.len();
    let mut sums = Vec::new();
    for k in 0..np {
        if (z[k] - z[k_f]).abs() > 1000.0 + 1e-9 {
            continue;
        }
        let bg = [
            detect::estimate_background_noise(chans[0][k].view()).0,
            detect::estimate_background_noise(chans[1][k].view()).0,
        ];
        for i in 0..fits[0].len() {
            if let (Some(a), Some(b)) = (fits[0][i][k], fits[1][i][k]) {
                sums.push((
                    spline::window_sum(&chans[0][k], a.x, a.y, 15, bg[0]),
                    spline::window_sum(&chans[1][k], b.x, b.y, 15, bg[1]),
                ));
            }
        }
    }
    let frac = spline::channel_fraction_from_sums(&sums).unwrap_or(0.5);
    // Stacks of a larger window for the spline only, if asked for. They are averaged, not solved jointly:
    // the window only exceeds the stacks' when the beads are far apart (it is capped by their spacing), and a
    // joint solve in windows this large costs several times the rest of the calibration.
    let wide: Option<PsfStacks> = (spline_window > window).then(|| {
        (0..2)
            .map(|c| {
                psf_stack(
                    &chans[c],
                    &fits[c],
                    spline_window,
                    spline_origins[c],
                    NEIGHBOUR_PASSES,
                )
            })
            .collect()
    });
    let (stacks, so) = match &wide {
        Some(st) => (st, spline_origins),
        None => (stacks, origins),
    };
    SplineModel::build_with_energy(
        stacks,
        z,
        so,
        frac,
        spline::DEFAULT_Z_SMOOTH_NM,
        Some(energy),
    )
    .ok()
    .map(Arc::new)
}

/// Default spline window per PSF window: 2.5 × holds the cubic PSF's halo over the whole depth range
/// (a smaller spline window leaves light outside the model that a bright emitter's faint "neighbours" are
/// then fitted to).
const SPLINE_WINDOW_PER_PSF_WINDOW: f64 = 2.5;
/// Largest default spline window per nearest-bead spacing: beyond ≈ 2.4 × the spacing the neighbours inside
/// each bead's window corrupt the averaged stacks.
const SPLINE_WINDOW_PER_BEAD_SPACING: f64 = 2.4;

/// Default side (px, odd) of the spline PSF's stacks: `SPLINE_WINDOW_PER_PSF_WINDOW` × the PSF window
/// `window`, at most `SPLINE_WINDOW_PER_BEAD_SPACING` × the smallest spacing of the calibration beads
/// `spacing_px` and the channel side `channel_px`, never below the PSF window.
pub(super) fn default_spline_window(window: usize, spacing_px: f64, channel_px: usize) -> usize {
    let odd_floor = |v: f64| {
        let w = v.floor().max(1.0) as usize;
        if w % 2 == 1 {
            w
        } else {
            w - 1
        }
    };
    let want = (SPLINE_WINDOW_PER_PSF_WINDOW * window as f64).ceil() as usize | 1;
    let by_spacing = if spacing_px.is_finite() {
        odd_floor(SPLINE_WINDOW_PER_BEAD_SPACING * spacing_px)
    } else {
        want
    };
    want.min(by_spacing)
        .min(odd_floor(channel_px as f64))
        .max(window)
}
