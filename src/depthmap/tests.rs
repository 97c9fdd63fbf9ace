//! Unit tests of the depth-map kernels: cubic sampling, the blur, the streaming minimum, the prior-aligned
//! pass, the smoothing filters, the response inversion and the NSR search.

use ndarray::Array2;

use super::aligned::{aligned_pass, CostVolume};
use super::kernels::{blur, sample_cubic};
use super::minimum::{Px, SIDE};
use super::nsr::{noise_gain, nsr_for_gain};
use super::response::isotonic;
use super::*;

#[test]
fn cubic_sampling_reproduces_quadratics_and_rejects_outside() {
    let (h, w) = (12, 15);
    let f = |x: f32, y: f32| 1.0 + 0.5 * x - 0.25 * y + 0.1 * x * y;
    let img: Vec<f32> = (0..h * w)
        .map(|i| f((i % w) as f32, (i / w) as f32))
        .collect();
    for &(x, y) in &[(3.3f32, 4.7f32), (7.5, 2.25), (10.9, 8.1)] {
        let v = sample_cubic(&img, h, w, x, y).unwrap();
        assert!((v - f(x, y)).abs() < 1e-3, "{v} vs {}", f(x, y));
    }
    assert!(sample_cubic(&img, h, w, -0.1, 3.0).is_none());
    assert!(sample_cubic(&img, h, w, 3.0, 11.2).is_none());
}

#[test]
fn blur_matches_direct_convolution() {
    let (h, w) = (9, 11);
    let img: Vec<f32> = (0..h * w).map(|i| ((i * 37) % 13) as f32).collect();
    let k = [0.1f32, 0.2, 0.4, 0.2, 0.1];
    let (mut out, mut tmp) = (vec![0.0; h * w], vec![0.0; h * w]);
    blur(&img, &mut out, &mut tmp, h, w, &k);
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (dy, ky) in k.iter().enumerate() {
                for (dx, kx) in k.iter().enumerate() {
                    let (yy, xx) = (y as isize + dy as isize - 2, x as isize + dx as isize - 2);
                    if yy >= 0 && xx >= 0 && yy < h as isize && xx < w as isize {
                        s += ky * kx * img[yy as usize * w + xx as usize];
                    }
                }
            }
            assert!((out[y * w + x] - s).abs() < 1e-4);
        }
    }
}

#[test]
fn streaming_minimum_keeps_neighbours_and_fits_the_vertex() {
    let curve = [5.0f32, 4.0, 2.0, 1.0, 3.0, 6.0];
    let mut p = Px::new();
    for (j, &f) in curve.iter().enumerate() {
        p.update(j as u32, f, j as f32 * 10.0);
    }
    assert_eq!(p.j, 3);
    assert_eq!(p.best, 1.0);
    assert_eq!(&p.lo[SIDE - 3..], &[5.0, 4.0, 2.0]);
    assert!(p.lo[..SIDE - 3].iter().all(|v| v.is_nan()));
    assert_eq!(&p.hi[..2], &[3.0, 6.0]);
    assert!(p.hi[2].is_nan());
    assert_eq!(p.inten, 30.0);
    assert!((p.sum - 21.0).abs() < 1e-6);
    // A sampled parabola: every fit width recovers its vertex exactly, also with more depths after the
    // minimum than the ring holds and with a window cut by the sweep end.
    for (n, len) in [(1usize, 30usize), (3, 30), (SIDE, 30), (SIDE, 9)] {
        let mut p = Px::new();
        for j in 0..len {
            let x = j as f32 - 5.3;
            p.update(j as u32, 2.0 + 0.5 * x * x, 0.0);
        }
        assert_eq!(p.j, 5);
        let (d, a, k) = p.vertex(n, 1.0);
        assert!((d - 0.3).abs() < 1e-3, "n = {n}, len = {len}: {d}");
        assert!(
            (a - 0.5).abs() < 1e-4,
            "n = {n}, len = {len}: curvature {a}"
        );
        // Five costs before the minimum at j = 5, len − 6 after it.
        assert_eq!(k, n.min(5).min(len - 6), "n = {n}, len = {len}");
    }
    // No neighbour on one side: no refinement.
    let mut p = Px::new();
    for (j, f) in [1.0f32, 2.0, 3.0].iter().enumerate() {
        p.update(j as u32, *f, 0.0);
    }
    assert_eq!(p.vertex(3, 1.0), (0.0, 0.0, 0));
}

#[test]
fn aligned_pass_removes_the_slope_bias_of_plain_aggregation() {
    // Per-pixel cost valleys at a curved, sloped surface t(p), sharper at larger depths (as the MTF makes
    // them sharper towards the middle of the range): plain aggregation (a constant prior) is pulled
    // towards the sharper side, the prior-aligned pass is not, even with a prior 250 nm off.
    let (h, w, nd) = (48usize, 48usize, 61usize);
    let (z0, step) = (-3000.0f64, 100.0f64);
    let t = Array2::from_shape_fn((h, w), |(y, x)| {
        (1500.0 * (x as f64 - 24.0) / 24.0 + 300.0 * (y as f64 / 9.0).sin()) as f32
    });
    let mut beta = vec![0.0f32; nd * h * w];
    for j in 0..nd {
        let z = z0 + step * j as f64;
        let a = (z / 3000.0).exp();
        for (i, &tv) in t.iter().enumerate() {
            beta[j * h * w + i] = (a * ((z - f64::from(tv)) / 1000.0).powi(2)) as f32;
        }
    }
    let vol = CostVolume {
        beta,
        nd,
        h,
        w,
        z0,
        step,
        corr_area: vec![5.0; nd],
    };
    let rms = |d: &Array2<f32>| {
        let (mut s, mut n) = (0.0f64, 0usize);
        for y in 12..h - 12 {
            for x in 12..w - 12 {
                s += f64::from(d[[y, x]] - t[[y, x]]).powi(2);
                n += 1;
            }
        }
        (s / n as f64).sqrt()
    };
    let flat = Array2::from_elem((h, w), 0.0f32);
    let (plain, _) = aligned_pass(&vol, flat.view(), 4.0, 9, 30);
    let prior = t.mapv(|v| v + 250.0);
    let (aligned, sd) = aligned_pass(&vol, prior.view(), 4.0, 9, 6);
    let (e_plain, e_aligned) = (rms(&plain), rms(&aligned));
    // About 92 nm plain and 12 nm aligned (the rest is the parabola fit of the skewed valleys).
    assert!(e_plain > 60.0, "plain aggregation rms {e_plain:.1} nm");
    assert!(
        e_aligned < 15.0,
        "aligned rms {e_aligned:.1} nm (plain {e_plain:.1} nm)"
    );
    assert!(sd.iter().all(|v| v.is_finite() && *v >= 0.0));
}

/// The noise-adaptive filter leaves noise-free depths alone, averages pure noise down by about the window
/// size and keeps a depth step that is large against the noise.
#[test]
fn noise_adaptive_filter_follows_the_noise() {
    let (h, w) = (64usize, 64usize);
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let truth = Array2::from_shape_fn((h, w), |(_, x)| if x < 32 { -1000.0f32 } else { 1000.0 });
    let noisy = truth.mapv(|v| {
        let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
        v + 100.0 * z as f32
    });
    let one = Array2::from_elem((h, w), 1.0f32);
    // No noise: unchanged.
    let zero = Array2::zeros((h, w));
    let out = noise_adaptive_filter(noisy.view(), zero.view(), one.view(), 3).expect("filter");
    let dmax = out
        .iter()
        .zip(noisy.iter())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(dmax < 1e-2, "changed by {dmax} nm without noise");
    // The true noise level: the error falls well below 100 nm away from the step, the step survives.
    let sd = Array2::from_elem((h, w), 100.0f32);
    let out = noise_adaptive_filter(noisy.view(), sd.view(), one.view(), 3).expect("filter");
    let rms = |x0: usize, x1: usize| {
        let (mut s, mut n) = (0.0f64, 0usize);
        for y in 0..h {
            for x in x0..x1 {
                s += f64::from(out[[y, x]] - truth[[y, x]]).powi(2);
                n += 1;
            }
        }
        (s / n as f64).sqrt()
    };
    let (flat, edge) = (rms(0, 26).max(rms(38, 64)), rms(30, 34));
    assert!(
        flat < 30.0,
        "rms {flat:.1} nm away from the step (noise 100 nm, 7×7 window)"
    );
    assert!(edge < 120.0, "rms {edge:.1} nm at the step");
    // Shape errors are reported.
    let small = Array2::zeros((h, w - 1));
    assert!(noise_adaptive_filter(noisy.view(), small.view(), one.view(), 3).is_err());
    assert!(noise_adaptive_filter(noisy.view(), sd.view(), one.view(), 0).is_err());
}

#[test]
fn response_inversion_is_monotone_and_exact_at_planes() {
    assert_eq!(isotonic(&[1.0, 3.0, 2.0, 4.0]), vec![1.0, 2.5, 2.5, 4.0]);
    // A 5 % compressed response: est = 0.95·true + 20.
    let true_nm: Vec<f64> = (0..9).map(|i| -4000.0 + 1000.0 * i as f64).collect();
    let measured: Vec<f64> = true_nm.iter().map(|z| 0.95 * z + 20.0).collect();
    let r = DepthResponse {
        est_nm: isotonic(&measured),
        true_nm: true_nm.clone(),
        measured_nm: measured,
    };
    for &z in &[-3700.0, -250.0, 0.0, 1234.0, 3999.0] {
        let c = r.correct(0.95 * z + 20.0);
        assert!((c - z).abs() < 1e-6, "{z} → {c}");
    }
    // Beyond the outermost planes: slope 1 from the end point.
    assert!((r.correct(0.95 * 4000.0 + 20.0 + 100.0) - 4100.0).abs() < 1e-6);
    // Flat stretch (pooled violators): a depth inside the stretch, and monotone around it.
    let f = DepthResponse {
        true_nm: vec![0.0, 100.0, 200.0, 300.0],
        est_nm: vec![0.0, 50.0, 50.0, 300.0],
        measured_nm: vec![0.0, 60.0, 40.0, 300.0],
    };
    let c = f.correct(50.0);
    assert!((100.0..=200.0).contains(&c), "{c}");
    assert!(f.correct(49.0) < c && c < f.correct(51.0));
}

#[test]
fn nsr_for_gain_inverts_noise_gain() {
    let hs: Vec<(f64, f64)> = (0..200)
        .map(|i| ((-(i as f64) / 30.0).exp(), 1.0 + (i % 2) as f64))
        .collect();
    for &k in &[1e-4, 1e-2, 0.3] {
        let g = noise_gain(&hs, k);
        let k2 = nsr_for_gain(&hs, g);
        assert!((k2 / k - 1.0).abs() < 1e-6, "{k} → {k2}");
    }
}

#[test]
fn guided_filter_preserves_edges_and_follows_confident_pixels() {
    // Depth steps where the guide steps; the right half has zero confidence and a wrong depth.
    let (h, w) = (20, 40);
    let guide = Array2::from_shape_fn((h, w), |(_, x)| if x < 20 { 0.0f32 } else { 1.0 });
    let depth = Array2::from_shape_fn((h, w), |(y, x)| {
        if x < 20 {
            100.0f32
        } else if y < 10 {
            500.0
        } else {
            -900.0 // unreliable pixels
        }
    });
    let wt = Array2::from_shape_fn(
        (h, w),
        |(y, x)| if x >= 20 && y >= 10 { 0.0f32 } else { 1.0 },
    );
    let out = guided_filter(
        depth.view(),
        guide.view(),
        wt.view(),
        GuidedParams {
            radius_px: 4,
            eps: 1e-4,
        },
    )
    .unwrap();
    // Left half stays at 100 right up to the edge; a pixel next to the unreliable block follows the
    // confident neighbours (500), not its own input.
    assert!((out[[5, 18]] - 100.0).abs() < 1.0, "{}", out[[5, 18]]);
    assert!((out[[11, 30]] - 500.0).abs() < 5.0, "{}", out[[11, 30]]);
}
