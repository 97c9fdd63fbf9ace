//! Tests of Wiener deconvolution against direct convolutions: points, sub-pixel shifts, origins, borders, noise gain, errors.

use super::*;
use ndarray::{Axis, Slice};
use std::ops::Range;

// `ndarray::s!` expands to `#[allow(unsafe_code)]`, which the crate-wide `forbid` rejects.
fn win<T>(a: &Array2<T>, r: Range<usize>, c: Range<usize>) -> ArrayView2<'_, T> {
    a.slice_axis(Axis(0), Slice::from(r))
        .slice_axis_move(Axis(1), Slice::from(c))
}

fn win_mut<T>(a: &mut Array2<T>, r: Range<usize>, c: Range<usize>) -> ArrayViewMut2<'_, T> {
    a.slice_axis_mut(Axis(0), Slice::from(r))
        .slice_axis_move(Axis(1), Slice::from(c))
}
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Continuous test kernel (unnormalised) at offset (dy, dx) px from its core: a Gaussian core plus an
/// L-shaped tail of Gaussians along +x and +y (like a cubic PSF's side lobes), ~25 px across.
fn kernel_fn(dy: f64, dx: f64) -> f64 {
    let s2 = 2.0 * 1.2f64.powi(2);
    let g = |y: f64, x: f64| (-(x * x + y * y) / s2).exp();
    let mut v = g(dy, dx);
    for t in 1..=16 {
        let a = 0.45 * (-(t as f64) / 6.0).exp();
        v += a * (g(dy, dx - t as f64) + g(dy - t as f64, dx));
    }
    v
}

/// 25×25 PSF sampled with its core at position (cy, cx) px (centre-of-first-pixel = 0.5), unit sum.
fn test_psf(cy: f64, cx: f64) -> Array2<f32> {
    let mut p = Array2::<f64>::from_shape_fn((25, 25), |(r, c)| {
        kernel_fn(r as f64 + 0.5 - cy, c as f64 + 0.5 - cx)
    });
    let s = p.sum();
    p /= s;
    p.mapv(|v| v as f32)
}

/// Naive direct "full-canvas" convolution: out[y][x] = Σ_i,j psf[i][j] · obj[y − (i − nr)][x − (j − nc)]
/// with (nr, nc) the integer origin pixel; zero outside `obj`.
fn direct_convolve(obj: &Array2<f64>, psf: &Array2<f32>, nr: i64, nc: i64) -> Array2<f64> {
    let (h, w) = obj.dim();
    let mut out = Array2::<f64>::zeros((h, w));
    for ((y, x), &a) in obj.indexed_iter() {
        if a == 0.0 {
            continue;
        }
        for ((i, j), &p) in psf.indexed_iter() {
            let yy = y as i64 + i as i64 - nr;
            let xx = x as i64 + j as i64 - nc;
            if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
                out[[yy as usize, xx as usize]] += a * f64::from(p);
            }
        }
    }
    out
}

/// Naive fully direct convolution (sum over all pixel pairs) for cross-checking `direct_convolve`.
fn brute_convolve(obj: &Array2<f64>, psf: &Array2<f32>, nr: i64, nc: i64) -> Array2<f64> {
    let (h, w) = obj.dim();
    Array2::from_shape_fn((h, w), |(y, x)| {
        let mut acc = 0.0;
        for ((i, j), &p) in psf.indexed_iter() {
            let sy = y as i64 - (i as i64 - nr);
            let sx = x as i64 - (j as i64 - nc);
            if sy >= 0 && sx >= 0 && (sy as usize) < h && (sx as usize) < w {
                acc += f64::from(p) * obj[[sy as usize, sx as usize]];
            }
        }
        acc
    })
}

/// Circular FFT convolution (full complex 2D FFT via rustfft) with a kernel defined on the canvas.
fn fft_convolve_circular(obj: &Array2<f64>, ker: &Array2<f64>) -> Array2<f64> {
    let (h, w) = obj.dim();
    let mut planner = FftPlanner::<f64>::new();
    let fw = planner.plan_fft_forward(w);
    let fh = planner.plan_fft_forward(h);
    let iw = planner.plan_fft_inverse(w);
    let ih = planner.plan_fft_inverse(h);
    let fft2 = |a: &Array2<Complex<f64>>, rows: &Arc<dyn Fft<f64>>, cols: &Arc<dyn Fft<f64>>| {
        let mut t = a.clone();
        for mut row in t.rows_mut() {
            let mut v: Vec<_> = row.iter().copied().collect();
            rows.process(&mut v);
            row.iter_mut().zip(v).for_each(|(d, s)| *d = s);
        }
        for mut col in t.columns_mut() {
            let mut v: Vec<_> = col.iter().copied().collect();
            cols.process(&mut v);
            col.iter_mut().zip(v).for_each(|(d, s)| *d = s);
        }
        t
    };
    let a = fft2(&obj.mapv(|v| Complex::new(v, 0.0)), &fw, &fh);
    let b = fft2(&ker.mapv(|v| Complex::new(v, 0.0)), &fw, &fh);
    let c = fft2(&(a * b), &iw, &ih);
    c.mapv(|z| z.re / (h * w) as f64)
}

/// Same as `direct_convolve` but via circular FFT on a canvas padded by the PSF size (no wrap).
fn fft_convolve(obj: &Array2<f64>, psf: &Array2<f32>, nr: i64, nc: i64) -> Array2<f64> {
    let (h, w) = obj.dim();
    let (ph, pw) = psf.dim();
    let (hh, ww) = (h + ph, w + pw);
    let mut big = Array2::<f64>::zeros((hh, ww));
    win_mut(&mut big, 0..h, 0..w).assign(obj);
    let mut ker = Array2::<f64>::zeros((hh, ww));
    for ((i, j), &p) in psf.indexed_iter() {
        let m = (i as i64 - nr).rem_euclid(hh as i64) as usize;
        let k = (j as i64 - nc).rem_euclid(ww as i64) as usize;
        ker[[m, k]] += f64::from(p);
    }
    win(&fft_convolve_circular(&big, &ker), 0..h, 0..w).to_owned()
}

/// Weighted centroid (row, col) px (centre = +0.5) of `img` in a (2r+1)² window around (pr, pc).
fn centroid(img: &Array2<f32>, pr: usize, pc: usize, rad: usize) -> (f64, f64, f64) {
    let (mut s, mut sy, mut sx) = (0.0, 0.0, 0.0);
    for r in pr - rad..=pr + rad {
        for c in pc - rad..=pc + rad {
            let v = f64::from(img[[r, c]]);
            s += v;
            sy += v * (r as f64 + 0.5);
            sx += v * (c as f64 + 0.5);
        }
    }
    (sy / s, sx / s, s)
}

fn argmax_near(img: &Array2<f32>, r0: usize, c0: usize, rad: usize) -> (usize, usize) {
    let mut best = (r0, c0);
    for r in r0.saturating_sub(rad)..(r0 + rad + 1).min(img.nrows()) {
        for c in c0.saturating_sub(rad)..(c0 + rad + 1).min(img.ncols()) {
            if img[[r, c]] > img[[best.0, best.1]] {
                best = (r, c);
            }
        }
    }
    best
}

#[test]
fn fast_len_has_small_factors() {
    assert_eq!(fast_fft_len(1), 2);
    assert_eq!(fast_fft_len(97), 98);
    assert_eq!(fast_fft_len(121), 126);
    assert_eq!(fast_fft_len(128), 128);
    assert_eq!(fast_fft_len(131), 140);
    for n in 1..600 {
        let m = fast_fft_len(n);
        assert!(
            m >= n && m.is_multiple_of(2) && m < n + n / 4 + 4,
            "{n} -> {m}"
        );
    }
}

#[test]
fn reference_convolutions_agree() {
    let psf = test_psf(6.5, 6.5);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let nd = Normal::new(0.0, 1.0).unwrap();
    let obj = Array2::from_shape_fn((37, 41), |_| nd.sample(&mut rng));
    let a = direct_convolve(&obj, &psf, 6, 6);
    let b = brute_convolve(&obj, &psf, 6, 6);
    let c = fft_convolve(&obj, &psf, 6, 6);
    let d1 = (&a - &b).mapv(f64::abs).fold(0.0f64, |m, &v| m.max(v));
    let d2 = (&a - &c).mapv(f64::abs).fold(0.0f64, |m, &v| m.max(v));
    assert!(d1 < 1e-12 && d2 < 1e-10, "{d1} {d2}");
    assert!(a.mapv(f64::abs).sum() > 1.0);
}

/// Integer-position points on a background, convolved by the L-tailed PSF, deconvolved with tiny NSR.
#[test]
fn recovers_integer_points_and_flux() {
    let psf = test_psf(6.5, 6.5); // core at pixel (6, 6)
    let (h, w) = (96, 112);
    let pts = [
        (20usize, 30usize, 1000.0),
        (50, 70, 2500.0),
        (75, 20, 600.0),
        (40, 85, 1500.0),
    ];
    let mut obj = Array2::<f64>::zeros((h, w));
    for &(r, c, a) in &pts {
        obj[[r, c]] = a;
    }
    let img = fft_convolve(&obj, &psf, 6, 6).mapv(|v| (v + 5.0) as f32);
    let mut wf = Wiener::new(h, w, psf.view(), (6.5, 6.5), 1e-7).unwrap();
    let out = wf.apply(img.view()).unwrap();
    for &(r, c, a) in &pts {
        let (pr, pc) = argmax_near(&out, r, c, 3);
        assert_eq!((pr, pc), (r, c));
        let (cy, cx, _) = centroid(&out.mapv(|v| v - 5.0), r, c, 2);
        let err = ((cy - (r as f64 + 0.5)).powi(2) + (cx - (c as f64 + 0.5)).powi(2)).sqrt();
        assert!(err < 0.05, "point ({r},{c}) centroid error {err}");
        let flux: f64 = win(&out, r - 6..r + 7, c - 6..c + 7)
            .iter()
            .map(|&v| f64::from(v) - 5.0)
            .sum();
        // Long-range ringing (dips of |H|² below the NSR) carries ~1 % outside 13×13; the total is exact.
        assert!((flux / a - 1.0).abs() < 0.02, "flux {flux} vs {a}");
        // Nearly a delta: the peak pixel holds most of the flux.
        let frac = f64::from(out[[r, c]] - 5.0) / a;
        eprintln!(
            "point ({r},{c}): centroid err {err:.4} px, 13×13 flux ratio {:.5}, peak fraction {frac:.3}",
            flux / a
        );
        assert!(frac > 0.6, "peak fraction {frac}");
    }
    let total: f64 = out.iter().map(|&v| f64::from(v) - 5.0).sum();
    let truth: f64 = pts.iter().map(|p| p.2).sum();
    eprintln!("total recovered flux / truth = {:.5}", total / truth);
    assert!(
        (total / truth - 1.0).abs() < 0.01,
        "total {total} vs {truth}"
    );
}

/// Sub-pixel points (analytic PSF sampled at fractional offsets) are recovered at the right position.
#[test]
fn recovers_subpixel_points() {
    let psf = test_psf(6.5, 6.5);
    let (h, w) = (64, 64);
    let pts = [(20.3, 17.8), (40.65, 44.2), (30.5, 50.5)];
    let img = Array2::from_shape_fn((h, w), |(r, c)| {
        let mut v = 2.0;
        for &(y, x) in &pts {
            v += 1000.0 * kernel_fn(r as f64 + 0.5 - y, c as f64 + 0.5 - x);
        }
        v as f32
    });
    let mut wf = Wiener::new(h, w, psf.view(), (6.5, 6.5), 1e-3).unwrap();
    let out = wf.apply(img.view()).unwrap();
    let bgl = out[[5, 5]];
    for &(y, x) in &pts {
        let (pr, pc) = argmax_near(&out, y as usize, x as usize, 2);
        let (cy, cx, _) = centroid(&out.mapv(|v| v - bgl), pr, pc, 3);
        let err = ((cy - y).powi(2) + (cx - x).powi(2)).sqrt();
        eprintln!("sub-pixel point ({y},{x}): centroid error {err:.4} px");
        assert!(err < 0.05, "({y},{x}) → ({cy},{cx}) err {err}");
    }
}

/// Same continuous PSF sampled at a different integer and sub-pixel placement in its array, with the
/// origin moved accordingly, must give the same deconvolution.
#[test]
fn origin_convention_is_consistent() {
    let (h, w) = (64, 80);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let nd = Normal::new(0.0, 1.0).unwrap();
    // The continuous kernel sampled with its core at (cy, cx) in a 31×31 array (no truncation).
    let psf_at = |cy: f64, cx: f64| {
        let mut p = Array2::<f64>::from_shape_fn((31, 31), |(r, c)| {
            kernel_fn(r as f64 + 0.5 - cy, c as f64 + 0.5 - cx)
        });
        let s = p.sum();
        p /= s;
        p.mapv(|v| v as f32)
    };
    let psf_a = psf_at(6.5, 6.5);
    let mut obj = Array2::<f64>::zeros((h, w));
    for k in 0..12 {
        obj[[8 + 4 * k, 10 + 5 * k]] = 500.0 + 50.0 * k as f64;
    }
    let img = (fft_convolve(&obj, &psf_a, 6, 6)
        + Array2::from_shape_fn((h, w), |_| 10.0 + nd.sample(&mut rng)))
    .mapv(|v| v as f32);
    let run = |psf: &Array2<f32>, origin: (f64, f64)| {
        Wiener::new(h, w, psf.view(), origin, 1e-3)
            .unwrap()
            .apply(img.view())
            .unwrap()
    };
    let reference = run(&psf_a, (6.5, 6.5));
    let peak = reference.fold(0.0f32, |m, &v| m.max(v));
    let rel_diff = |out: &Array2<f32>| {
        (out - &reference)
            .mapv(f32::abs)
            .fold(0.0f32, |m, &v| m.max(v))
            / peak
    };
    // Integer move of the PSF inside its array by (3, 2) px, origin moved by the same amount.
    let mut psf_b = Array2::<f32>::zeros((31, 31));
    win_mut(&mut psf_b, 3..31, 2..31).assign(&win(&psf_a, 0..28, 0..29));
    let d_int = rel_diff(&run(&psf_b, (9.5, 8.5)));
    // Sub-pixel move: the kernel sampled with its core at (9.8, 6.2) px, origin (9.8, 6.2).
    let psf_c = psf_at(9.8, 6.2);
    let d_sub = rel_diff(&run(&psf_c, (9.8, 6.2)));
    // Wrong sign of the fractional part must be detectably different.
    let d_wrong = rel_diff(&run(&psf_c, (9.2, 6.8)));
    // Ignoring the fractional part (rounding the origin) must also differ.
    let d_round = rel_diff(&run(&psf_c, (9.5, 6.5)));
    eprintln!("origin: integer {d_int:.2e}, sub-pixel {d_sub:.2e}, wrong sign {d_wrong:.2e}, rounded {d_round:.2e} (max |Δ| / peak)");
    assert!(d_int < 1e-4, "integer move: {d_int}");
    assert!(d_sub < 5e-3, "sub-pixel move: {d_sub}");
    assert!(d_wrong > 0.05 && d_round > 0.02, "{d_wrong} {d_round}");
}

/// For NSR ≫ |H|², G ≈ H*/NSR: NSR·out equals the cross-correlation of the frame with the PSF
/// (smooth), checked against a direct sum in the interior.
#[test]
fn large_nsr_is_a_smooth_correlation() {
    let psf = test_psf(6.5, 6.5);
    let (h, w) = (72, 72);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let nd = Normal::new(0.0, 1.0).unwrap();
    let img = Array2::from_shape_fn((h, w), |_| (20.0 + 3.0 * nd.sample(&mut rng)) as f32);
    let nsr = 1e6;
    let out = Wiener::new(h, w, psf.view(), (6.5, 6.5), nsr)
        .unwrap()
        .apply(img.view())
        .unwrap();
    // Interior: correlation window fully inside the frame.
    let mut maxrel = 0.0f64;
    for r in 6..h - 19 {
        for c in 6..w - 19 {
            let mut acc = 0.0f64;
            for ((i, j), &p) in psf.indexed_iter() {
                acc += f64::from(p) * f64::from(img[[r + i - 6, c + j - 6]]);
            }
            let got = f64::from(out[[r, c]]) * (nsr + 1.0);
            maxrel = maxrel.max((got / acc - 1.0).abs());
        }
    }
    assert!(maxrel < 1e-4, "max relative deviation {maxrel}");
    // Smoothness: the high-pass energy relative to the variance drops by a large factor.
    let rough = |a: &Array2<f32>| {
        let m = a.mean().unwrap_or(0.0);
        let var: f64 = a.iter().map(|&v| f64::from(v - m).powi(2)).sum();
        let mut lap = 0.0f64;
        for r in 1..h - 1 {
            for c in 1..w - 1 {
                let l =
                    4.0 * a[[r, c]] - a[[r - 1, c]] - a[[r + 1, c]] - a[[r, c - 1]] - a[[r, c + 1]];
                lap += f64::from(l).powi(2);
            }
        }
        lap / var
    };
    let (r_in, r_out) = (rough(&img), rough(&out));
    assert!(r_out < 0.05 * r_in, "roughness {r_out} vs input {r_in}");
}

/// Spots near the borders and corners (tails cut off by the frame edge) are recovered at the right
/// pixel with bounded artefacts and flux errors; the default taper beats a constant background fill
/// and a long taper, and a boundary refinement pass improves further at low NSR.
#[test]
fn border_spots_have_small_artefacts() {
    let psf = test_psf(6.5, 6.5);
    let (h, w) = (80, 80);
    let bg = 30.0;
    // Simulate on a larger canvas so tails leaving the frame are truly lost; crop the frame at (16, 16).
    let mut obj = Array2::<f64>::zeros((h + 32, w + 32));
    let spots = [
        (2usize, 40usize),
        (40, 1),
        (77, 60),
        (60, 78),
        (1, 1),
        (78, 78),
        (40, 40),
    ];
    let amp = 2000.0;
    for &(r, c) in &spots {
        obj[[r + 16, c + 16]] = amp;
    }
    let full = direct_convolve(&obj, &psf, 6, 6);
    let img = win(&full, 16..16 + h, 16..16 + w).mapv(|v| (v + bg) as f32);
    // (worst |artefact| outside 7×7 boxes around the spots, worst |7×7 flux / interior flux − 1|),
    // artefact relative to the interior spot's 7×7 flux.
    let score = |o: &Array2<f64>| {
        let flux = |r: usize, c: usize| {
            win(
                o,
                r.saturating_sub(3)..(r + 4).min(h),
                c.saturating_sub(3)..(c + 4).min(w),
            )
            .sum()
        };
        let reference = flux(40, 40);
        let mut worst = 0.0f64;
        for ((r, c), &v) in o.indexed_iter() {
            if !spots
                .iter()
                .any(|&(sr, sc)| r.abs_diff(sr) <= 3 && c.abs_diff(sc) <= 3)
            {
                worst = worst.max(v.abs());
            }
        }
        let ferr = spots
            .iter()
            .map(|&(r, c)| (flux(r, c) / reference - 1.0).abs())
            .fold(0.0f64, f64::max);
        (worst / reference, ferr)
    };
    let run = |nsr: f64, taper_px: f64, boundary_refinements: usize| {
        let opts = WienerOptions {
            taper_px,
            boundary_refinements,
        };
        let mut wf = Wiener::with_options(h, w, psf.view(), (6.5, 6.5), nsr, &opts).unwrap();
        let out = wf.apply(img.view()).unwrap();
        for &(r, c) in &spots {
            assert_eq!(
                argmax_near(&out, r, c, 3),
                (r, c),
                "nsr {nsr} taper {taper_px}"
            );
        }
        score(&out.mapv(|v| f64::from(v) - bg))
    };
    for nsr in [1e-4, 1e-2] {
        let ours = run(nsr, 3.0, 0);
        let constant = run(nsr, 1.0, 0);
        let long = run(nsr, 1e6, 0);
        let refined = run(nsr, 3.0, 1);
        eprintln!(
            "border nsr {nsr:.0e} (artefact, flux error): 3-px taper {ours:.4?}, refined {refined:.4?}, \
             constant fill {constant:.4?}, half-gap taper {long:.4?}"
        );
        assert!(ours.0 < 0.8 * constant.0, "{ours:?} vs {constant:?}");
        if nsr < 1e-3 {
            assert!(ours.1 < 0.5 * constant.1, "{ours:?} vs {constant:?}");
        }
        assert!(ours.1 < long.1, "{ours:?} vs {long:?}");
        assert!(
            refined.0 <= ours.0 * 1.1 && refined.1 <= ours.1,
            "{refined:?} vs {ours:?}"
        );
        if nsr < 1e-3 {
            assert!(ours.0 < 0.04 && ours.1 < 0.4, "{ours:?}");
            assert!(refined.0 < 0.025 && refined.1 < 0.15, "{refined:?}");
        } else {
            assert!(ours.0 < 0.015 && ours.1 < 0.25, "{ours:?}");
        }
    }
}

#[test]
fn noise_gain_predicts_output_variance() {
    let psf = test_psf(6.5, 6.5);
    let (h, w) = (128, 128);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let nd = Normal::new(0.0, 1.0).unwrap();
    let img = Array2::from_shape_fn((h, w), |_| nd.sample(&mut rng) as f32);
    let mut wf = Wiener::new(h, w, psf.view(), (6.5, 6.5), 1e-2).unwrap();
    let out = wf.apply(img.view()).unwrap();
    let inner = win(&out, 16..h - 16, 16..w - 16);
    let m = inner.mean().unwrap();
    let var = inner.iter().map(|&v| f64::from(v - m).powi(2)).sum::<f64>() / inner.len() as f64;
    let g = wf.noise_gain();
    assert!(
        g > 0.0 && (var / g - 1.0).abs() < 0.15,
        "variance {var} vs predicted {g}"
    );
}

#[test]
fn errors_on_bad_input() {
    let psf = test_psf(6.5, 6.5);
    let mut wf = Wiener::new(32, 40, psf.view(), (6.5, 6.5), 1e-3).unwrap();
    let a = Array2::<f32>::zeros((32, 41));
    let mut o = Array2::<f32>::zeros((32, 40));
    assert!(matches!(
        wf.apply_into(a.view(), o.view_mut()),
        Err(DeconvError::ShapeMismatch { .. })
    ));
    let a = Array2::<f32>::zeros((32, 40));
    let mut o2 = Array2::<f32>::zeros((40, 32));
    assert!(matches!(
        wf.apply_into(a.view(), o2.view_mut()),
        Err(DeconvError::ShapeMismatch { .. })
    ));
    let mut b = Array2::<f32>::zeros((32, 40));
    b[[3, 4]] = f32::NAN;
    assert!(matches!(
        wf.apply_into(b.view(), o.view_mut()),
        Err(DeconvError::NonFiniteInput { row: 3, col: 4 })
    ));
    assert!(wf.apply_into(a.view(), o.view_mut()).is_ok());
    let v = psf.view();
    assert!(matches!(
        Wiener::new(0, 4, v, (6.5, 6.5), 1e-3),
        Err(DeconvError::InvalidFrameSize { .. })
    ));
    assert!(matches!(
        Wiener::new(8, 8, v, (6.5, 6.5), f64::NAN),
        Err(DeconvError::InvalidNsr(_))
    ));
    assert!(matches!(
        Wiener::new(8, 8, v, (6.5, 6.5), -1.0),
        Err(DeconvError::InvalidNsr(_))
    ));
    assert!(matches!(
        Wiener::new(8, 8, v, (26.0, 6.5), 1e-3),
        Err(DeconvError::InvalidOrigin { .. })
    ));
    assert!(matches!(
        Wiener::new(8, 8, v, (f64::NAN, 6.5), 1e-3),
        Err(DeconvError::InvalidOrigin { .. })
    ));
    let z = Array2::<f32>::zeros((5, 5));
    assert!(matches!(
        Wiener::new(8, 8, z.view(), (2.5, 2.5), 1e-3),
        Err(DeconvError::PsfSumNotPositive(_))
    ));
    let mut n = Array2::<f32>::ones((5, 5));
    n[[1, 2]] = f32::INFINITY;
    assert!(matches!(
        Wiener::new(8, 8, n.view(), (2.5, 2.5), 1e-3),
        Err(DeconvError::NonFinitePsf { row: 1, col: 2 })
    ));
    let e = Array2::<f32>::zeros((0, 5));
    assert!(matches!(
        Wiener::new(8, 8, e.view(), (0.0, 2.5), 1e-3),
        Err(DeconvError::InvalidPsfSize { .. })
    ));
    assert!(wiener_nsr_from_noise(-1.0, 1.0).is_err());
    assert!(wiener_nsr_from_noise(1.0, 0.0).is_err());
    assert!(sparse_point_nsr(1.0, f64::NAN, 1e-3).is_err());
}

#[test]
fn nsr_helpers_and_centres() {
    assert!((wiener_nsr_from_noise(4.0, 2.0).unwrap() - 2.0).abs() < 1e-15);
    // σ² = 25, A = 1000, ρ = 1e-3 → 25 / (1e-3 · 1e6) = 0.025
    assert!((sparse_point_nsr(25.0, 1000.0, 1e-3).unwrap() - 0.025).abs() < 1e-12);
    let psf = test_psf(6.5, 6.5);
    assert_eq!(geometric_centre(psf.view()), (12.5, 12.5));
    let (cy, cx) = psf_centroid(psf.view()).unwrap();
    // Symmetric L tail: centroid on the diagonal, pulled towards +x/+y from the core.
    assert!((cy - cx).abs() < 1e-5 && cy > 7.0 && cy < 12.0, "{cy} {cx}");
    let mut d = Array2::<f32>::zeros((4, 6));
    d[[1, 4]] = 2.0;
    assert_eq!(psf_centroid(d.view()), Some((1.5, 4.5)));
}

/// A delta PSF at any origin pixel is a pure shift; with NSR = 0 the output equals the shifted input.
#[test]
fn delta_psf_is_identity_or_shift() {
    let (h, w) = (20, 30);
    let img = Array2::from_shape_fn((h, w), |(r, c)| ((r * 7 + c * 3) % 11) as f32);
    let mut d = Array2::<f32>::zeros((3, 3));
    d[[1, 1]] = 1.0;
    let out = Wiener::new(h, w, d.view(), (1.5, 1.5), 0.0)
        .unwrap()
        .apply(img.view())
        .unwrap();
    let e = (&out - &img).mapv(f32::abs).fold(0.0f32, |m, &v| m.max(v));
    assert!(e < 1e-4, "identity error {e}");
    // Origin one pixel left of the delta: the PSF shifts content by +1 col, so deconvolution moves it
    // back by −1 col: out[r][c] = img[r][c + 1].
    let out = Wiener::new(h, w, d.view(), (1.5, 0.5), 0.0)
        .unwrap()
        .apply(img.view())
        .unwrap();
    for r in 0..h {
        for c in 0..w - 1 {
            assert!((out[[r, c]] - img[[r, c + 1]]).abs() < 1e-4);
        }
    }
}
