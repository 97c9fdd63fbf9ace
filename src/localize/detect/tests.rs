//! Tests of detection: accuracy, false alarms, the joint statistic and its AVX2 scan, tie rules.

use super::*;
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

/// Pixel-integrated isotropic Gaussian spot of `photons` at (x, y) px (centre-of-first-pixel = 0.5).
fn add_spot(img: &mut Array2<f64>, x: f64, y: f64, sigma: f64, photons: f64) {
    let erf_int = |a: f64, b: f64, m: f64| {
        let s = sigma * std::f64::consts::SQRT_2;
        0.5 * (libm::erf((b - m) / s) - libm::erf((a - m) / s))
    };
    let (h, w) = img.dim();
    for r in 0..h {
        let fy = erf_int(r as f64, r as f64 + 1.0, y);
        if fy < 1e-12 {
            continue;
        }
        for c in 0..w {
            img[[r, c]] += photons * fy * erf_int(c as f64, c as f64 + 1.0, x);
        }
    }
}

fn poisson_noise(mean: &Array2<f64>, rng: &mut ChaCha8Rng) -> Array2<f32> {
    mean.mapv(|m| {
        if m > 0.0 {
            Poisson::new(m).map_or(0.0, |p| p.sample(rng) as f32)
        } else {
            0.0
        }
    })
}

/// Φ̄(x) = P(N(0, 1) > x).
fn upper_tail(x: f64) -> f64 {
    0.5 * libm::erfc(x / std::f64::consts::SQRT_2)
}

fn white_noise(h: usize, w: usize, rng: &mut ChaCha8Rng) -> Array2<f32> {
    let n = Normal::new(0.0, 1.0).expect("normal");
    Array2::from_shape_fn((h, w), |_| n.sample(rng) as f32)
}

/// A near-identity affine channel map of an `h × w` region (channel-2 px per channel-1 pixel) and a
/// 43-depth disparity segment running diagonally (px), for the joint-statistic tests.
fn skewed_map_and_segment(h: usize, w: usize) -> [Vec<(f32, f32)>; 2] {
    let map = (0..h * w)
        .map(|i| {
            let (x, y) = ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5);
            (1.3 + 0.999 * x - 0.01 * y, -0.7 + 0.01 * x + 0.999 * y)
        })
        .collect();
    let offsets = (0..43)
        .map(|k| (-9.0 + 0.53 * k as f32, 6.0 - 0.37 * k as f32))
        .collect();
    [map, offsets]
}

/// Add a Gaussian spot of peak height `amp` at (x, y) px (pixel-centre convention) to `img`.
fn add_peak(img: &mut Array2<f32>, x: f64, y: f64, sigma: f64, amp: f64) {
    for ((r, c), v) in img.indexed_iter_mut() {
        let d2 = (c as f64 + 0.5 - x).powi(2) + (r as f64 + 0.5 - y).powi(2);
        *v += (amp * (-0.5 * d2 / (sigma * sigma)).exp()) as f32;
    }
}

#[test]
fn joint_statistic_finds_a_pair_below_both_channel_thresholds() {
    // Channel 2 is channel 1 shifted by (7.3, −2.1) px; depth k displaces it by k·(0.5, 0.2) px. An
    // emitter at depth 12 has a normalised peak of 3.8 in each channel: below a 5σ per-channel threshold,
    // (3.8 + 3.8)/√2 = 5.37 jointly (unit noise on the sum).
    let (h, w) = (96, 96);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut n1 = white_noise(h, w, &mut rng);
    let mut n2 = white_noise(h, w, &mut rng);
    // Deconvolved noise is smooth: average 2×2 blocks (then rescale to unit σ) so the spot is not a
    // single-pixel event.
    for img in [&mut n1, &mut n2] {
        let src = img.clone();
        for r in 0..h {
            for c in 0..w {
                let (r1, c1) = ((r + 1).min(h - 1), (c + 1).min(w - 1));
                img[[r, c]] = 0.5 * (src[[r, c]] + src[[r1, c]] + src[[r, c1]] + src[[r1, c1]]);
            }
        }
    }
    let shift = (7.3f32, -2.1f32);
    let map: Vec<(f32, f32)> = (0..h * w)
        .map(|i| {
            (
                (i % w) as f32 + 0.5 + shift.0,
                (i / w) as f32 + 0.5 + shift.1,
            )
        })
        .collect();
    let offsets: Vec<(f32, f32)> = (0..25).map(|k| (0.5 * k as f32, 0.2 * k as f32)).collect();
    let (x1, y1, k_true) = (40.5, 50.5, 12usize);
    let (x2, y2) = (
        x1 + f64::from(shift.0 + offsets[k_true].0),
        y1 + f64::from(shift.1 + offsets[k_true].1),
    );
    add_peak(&mut n1, x1, y1, 1.5, 3.8);
    add_peak(&mut n2, x2, y2, 1.5, 3.8);
    let mut det = Detector::new();
    let mut peaks = Vec::new();
    for (img, (x, y)) in [(&n1, (x1, y1)), (&n2, (x2, y2))] {
        det.peaks_into(img.view(), 5.0, 3, 2, &mut peaks);
        assert!(
            !peaks
                .iter()
                .any(|&(r, c, _)| (c as f64 + 0.5 - x).hypot(r as f64 + 0.5 - y) < 3.0),
            "the spot is above the per-channel threshold: {peaks:?}"
        );
    }
    let mut stat = Array2::<f32>::zeros((h, w));
    let mut best = Vec::new();
    joint_statistic_into(
        n1.view(),
        n2.view(),
        &map,
        &offsets,
        1.5,
        4,
        f64::NEG_INFINITY,
        &mut stat,
        &mut best,
        &mut Vec::new(),
    )
    .expect("shapes match");
    det.peaks_into(stat.view(), 4.8, 3, 4, &mut peaks);
    let hit = peaks
        .iter()
        .find(|&&(r, c, _)| (c as f64 + 0.5 - x1).hypot(r as f64 + 0.5 - y1) < 1.5)
        .copied();
    let (r, c, v) = hit.unwrap_or_else(|| panic!("joint peak missing: {peaks:?}"));
    let k = usize::from(best[r * w + c]);
    // The depth's channel-2 position is within the spot's width of the true one (steps are 0.54 px).
    let dk = f64::from(offsets[k].0 - offsets[k_true].0)
        .hypot(f64::from(offsets[k].1 - offsets[k_true].1));
    assert!(dk <= 2.0, "depth {k}, want {k_true}");
    assert!((4.8..7.0).contains(&v), "joint value {v}");
    // Noise alone rarely reaches 4.8σ jointly on this small frame (the spot is the only strong peak).
    assert!(peaks.len() <= 2, "{} joint peaks", peaks.len());
    // Shape errors are errors, not panics.
    let mut small = Array2::<f32>::zeros((h - 1, w));
    assert!(joint_statistic_into(
        n1.view(),
        n2.view(),
        &map,
        &offsets,
        1.5,
        4,
        f64::NEG_INFINITY,
        &mut small,
        &mut best,
        &mut Vec::new()
    )
    .is_err());
    assert!(joint_statistic_into(
        n1.view(),
        n2.view(),
        &map[1..],
        &offsets,
        1.5,
        4,
        f64::NEG_INFINITY,
        &mut stat,
        &mut best,
        &mut Vec::new()
    )
    .is_err());
}

/// The clipped lane sums of the AVX2 kernel equal the portable lanes bit for bit, and both match a plain
/// f64 loop: values on the clip bounds, outside them, NaN and ±∞ among noise.
#[test]
fn clipped_lane_sums_avx2_equals_portable() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut v: Vec<f32> = (0..8 * 517).map(|_| rng.gen_range(-4.0f32..9.0)).collect();
    for (i, x) in v.iter_mut().enumerate() {
        match i % 97 {
            0 => *x = f32::NAN,
            1 => *x = f32::INFINITY,
            2 => *x = f32::NEG_INFINITY,
            3 => *x = -1.5,
            4 => *x = 6.25,
            _ => {}
        }
    }
    let (chunks, rest) = v.as_chunks::<MOMENT_LANES>();
    assert!(rest.is_empty());
    for (lo, hi) in [
        (-1.5, 6.25),
        (f64::NEG_INFINITY, f64::INFINITY),
        (2.0, 2.5),
        (9.5, 10.0),
    ] {
        let shift = if lo.is_finite() { 0.5 * (lo + hi) } else { 1.0 };
        let p = simd::clipped_lane_sums_portable(chunks, lo, hi, shift);
        let kept: Vec<f64> = v
            .iter()
            .map(|&x| f64::from(x))
            .filter(|x| x.is_finite() && *x >= lo && *x <= hi)
            .collect();
        let n: f64 = p[0].iter().sum();
        let s: f64 = p[1].iter().sum();
        let s2: f64 = p[2].iter().sum();
        assert_eq!(n as usize, kept.len(), "[{lo}, {hi}]");
        let (es, es2) = kept.iter().fold((0.0, 0.0), |(a, b), x| {
            (a + (x - shift), b + (x - shift) * (x - shift))
        });
        assert!(
            (s - es).abs() <= 1e-9 * (1.0 + es2),
            "[{lo}, {hi}]: {s} vs {es}"
        );
        assert!(
            (s2 - es2).abs() <= 1e-9 * (1.0 + es2),
            "[{lo}, {hi}]: {s2} vs {es2}"
        );
        if let Some(t) = crate::util::simd::Avx2Fma::available() {
            let a = crate::util::simd::clipped_lane_sums_with(Some(t), chunks, lo, hi, shift);
            for k in 0..3 {
                for t in 0..MOMENT_LANES {
                    assert_eq!(
                        a[k][t].to_bits(),
                        p[k][t].to_bits(),
                        "[{lo}, {hi}] sum {k} lane {t}"
                    );
                }
            }
        }
    }
}

#[test]
fn joint_statistic_avx2_scan_equals_the_scalar_one() {
    if !crate::util::simd::simd_available() {
        eprintln!("CPU without AVX2/FMA: only the scalar scan exists");
        return;
    }
    // Interpolated samples (fractional map and offsets, a slight rotation), depths running off every
    // edge of channel 2, a depth count that is not a multiple of 8, NaN pixels, and ties (a flat
    // plateau in channel 2).
    let (h, w) = (48usize, 52usize);
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let n1 = white_noise(h, w, &mut rng).mapv(|v| v + 1.0);
    let mut n2 = white_noise(h + 6, w + 9, &mut rng).mapv(|v| 2.0 * v);
    n2[[7, 9]] = f32::NAN;
    for r in 20..24 {
        for c in 30..36 {
            n2[[r, c]] = 4.0;
        }
    }
    let [map, offsets] = skewed_map_and_segment(h, w);
    let run = |simd: bool| {
        crate::util::simd::set_simd_enabled(simd);
        let mut stat = Array2::<f32>::zeros((h, w));
        let mut best = Vec::new();
        joint_statistic_into(
            n1.view(),
            n2.view(),
            &map,
            &offsets,
            1.5,
            1,
            f64::NEG_INFINITY,
            &mut stat,
            &mut best,
            &mut Vec::new(),
        )
        .expect("shapes match");
        crate::util::simd::set_simd_enabled(true);
        (stat, best)
    };
    let (sa, ba) = run(false);
    let (sb, bb) = run(true);
    assert_eq!(ba, bb, "best depths differ");
    assert!(sa.iter().zip(&sb).all(|(a, b)| a.to_bits() == b.to_bits()));
    // Not vacuous: many pixels have a depth, some of them past the first 8·⌊43/8⌋ = 40 depths.
    let found = ba.iter().filter(|&&k| k != u16::MAX).count();
    assert!(found > h * w / 4, "{found} pixels with a depth");
    assert!(ba.iter().any(|&k| k != u16::MAX && k >= 40));
}

/// The sliding box maxima equal a brute-force maximum (boxes clipped at the edges, NaN ignored, boxes
/// wider or taller than the image, single rows and columns).
#[test]
fn box_maxima_equal_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let mut buf = Vec::new();
    for &(w, h) in &[(1usize, 1usize), (7, 1), (1, 9), (13, 11), (40, 23)] {
        let mut img = white_noise(h, w, &mut rng);
        img[[h / 2, w / 2]] = f32::NAN;
        let sl = img.as_slice().expect("contiguous");
        for &(bw, bh) in &[(1usize, 1usize), (2, 3), (5, 4), (9, 17), (45, 30)] {
            let off = box_max(sl, w, h, bw, bh, &mut buf);
            for r in 0..h {
                for c in 0..w {
                    let mut m = f32::NEG_INFINITY;
                    for rr in r..(r + bh).min(h) {
                        for cc in c..(c + bw).min(w) {
                            let v = sl[rr * w + cc];
                            if v > m {
                                m = v;
                            }
                        }
                    }
                    assert_eq!(
                        buf[off + r * w + c],
                        m,
                        "{w}×{h}, box {bw}×{bh}, ({r}, {c})"
                    );
                }
            }
        }
    }
}

/// Skipping the pixels whose bound cannot exceed the threshold changes no pixel above it and so no
/// peak above it, and skips most pixels of a noise frame (rotated map, depths off the edges, NaN).
#[test]
fn joint_statistic_above_a_threshold_has_the_full_statistics_peaks() {
    let (h, w) = (64usize, 70usize);
    let mut rng = ChaCha8Rng::seed_from_u64(29);
    let mut n1 = white_noise(h, w, &mut rng);
    let mut n2 = white_noise(h + 6, w + 9, &mut rng);
    n2[[7, 9]] = f32::NAN;
    // Two spots, matched across the channels at depths 12 and 30, and one in channel 2 alone.
    let [map, offsets] = skewed_map_and_segment(h, w);
    for &(r, c, k, amp) in &[(20usize, 25usize, 12usize, 6.0f32), (45, 50, 30, 9.0)] {
        n1[[r, c]] += amp;
        let (mx, my) = map[r * w + c];
        let (x2, y2) = (mx + offsets[k].0, my + offsets[k].1);
        let (c2, r2) = ((x2 - 0.5).round() as usize, (y2 - 0.5).round() as usize);
        n2[[r2, c2]] += amp;
    }
    n2[[40, 12]] += 12.0;
    let stat_of = |above: f64| {
        let mut stat = Array2::<f32>::zeros((h, w));
        let (mut best, mut bx) = (Vec::new(), Vec::new());
        joint_statistic_into(
            n1.view(),
            n2.view(),
            &map,
            &offsets,
            1.5,
            2,
            above,
            &mut stat,
            &mut best,
            &mut bx,
        )
        .expect("shapes match");
        (stat, best)
    };
    let (full, full_best) = stat_of(f64::NEG_INFINITY);
    let mut det = Detector::new();
    // (The residual detection's threshold is 6σ.)
    for t in [4.0f64, 5.0, 6.0] {
        let (part, part_best) = stat_of(t);
        let mut skipped = 0;
        for i in 0..h * w {
            let (a, b) = (full.as_slice().unwrap()[i], part.as_slice().unwrap()[i]);
            if f64::from(a) > t {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "t {t}: pixel {i} above the threshold"
                );
                assert_eq!(full_best[i], part_best[i]);
            } else if b == f32::NEG_INFINITY && a > f32::NEG_INFINITY {
                skipped += 1;
            } else {
                assert_eq!(a.to_bits(), b.to_bits());
            }
        }
        let (mut pa, mut pb) = (Vec::new(), Vec::new());
        det.peaks_into(full.view(), t, 3, 2, &mut pa);
        det.peaks_into(part.view(), t, 3, 2, &mut pb);
        assert_eq!(pa, pb, "t {t}: peaks differ");
        assert!(!pa.is_empty());
        let computed = full.iter().filter(|v| **v > f32::NEG_INFINITY).count();
        eprintln!(
            "t {t}: {skipped} of {computed} pixels skipped, {} peaks",
            pa.len()
        );
        if t >= 6.0 {
            assert!(
                skipped * 2 > computed,
                "t {t}: only {skipped} of {computed} pixels skipped"
            );
        }
    }
}

#[test]
fn joint_statistic_false_alarm_rate_matches_the_closed_form() {
    // White unit noise, depths 2 px apart along x at pixel centres (no interpolation): for a pixel with
    // n1 = a the K channel-2 samples are independent, so
    //   P(stat > T) = ∫_{a ≥ m} φ(a) [1 − (1 − Φ̄(max(m, √2·T − a)))^K] da.
    let (h, w, k_depths, m) = (220usize, 220usize, 16usize, 1.5f64);
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let n1 = white_noise(h, w, &mut rng);
    let n2 = white_noise(h, w + 2 * k_depths, &mut rng);
    let map: Vec<(f32, f32)> = (0..h * w)
        .map(|i| ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5))
        .collect();
    let offsets: Vec<(f32, f32)> = (0..k_depths).map(|k| (2.0 * k as f32, 0.0)).collect();
    let mut stat = Array2::<f32>::zeros((h, w));
    let mut best = Vec::new();
    joint_statistic_into(
        n1.view(),
        n2.view(),
        &map,
        &offsets,
        m as f32,
        0,
        f64::NEG_INFINITY,
        &mut stat,
        &mut best,
        &mut Vec::new(),
    )
    .expect("shapes match");
    let expected = |t: f64| {
        // Simpson's rule over a ∈ [m, 9].
        let (lo, hi, n) = (m, 9.0, 2000usize);
        let dx = (hi - lo) / n as f64;
        let f = |a: f64| {
            let phi = (-0.5 * a * a).exp() / (2.0 * std::f64::consts::PI).sqrt();
            let b = (std::f64::consts::SQRT_2 * t - a).max(m);
            phi * (1.0 - (1.0 - upper_tail(b)).powi(k_depths as i32))
        };
        let mut s = f(lo) + f(hi);
        for i in 1..n {
            s += f(lo + i as f64 * dx) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        s * dx / 3.0
    };
    let total = (h * w) as f64;
    for t in [2.5, 3.0, 3.5] {
        let got = stat.iter().filter(|&&v| f64::from(v) > t).count() as f64 / total;
        let want = expected(t);
        eprintln!("T = {t}: rate {got:.5}, closed form {want:.5}");
        // Counts are ≥ 400 here; neighbouring pixels share channel-2 samples, so allow 10 %.
        assert!(
            (got / want - 1.0).abs() < 0.10,
            "T = {t}: rate {got}, closed form {want}"
        );
    }
    // Without the depth search the rate would be the single-sum tail, far lower: the test can tell.
    let single = upper_tail(3.0);
    assert!(expected(3.0) > 3.0 * single);
}

#[test]
fn finds_gaussian_spots_with_accurate_centroids() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let (h, w) = (128, 128);
    let (bg, photons, sigma) = (20.0, 3000.0, 1.0);
    let mut mean = Array2::<f64>::from_elem((h, w), bg);
    let mut truth = Vec::new();
    for i in 0..5 {
        for j in 0..5 {
            let x = 12.0 + 25.0 * j as f64 + rng.gen_range(-0.5..0.5);
            let y = 12.0 + 25.0 * i as f64 + rng.gen_range(-0.5..0.5);
            add_spot(&mut mean, x, y, sigma, photons);
            truth.push((x, y));
        }
    }
    let img = poisson_noise(&mean, &mut rng);
    let params = DetectParams::default();
    let found = candidates(img.view(), &params);
    assert_eq!(found.len(), truth.len(), "found {}", found.len());
    let mut worst = 0.0f64;
    let mut sq = 0.0f64;
    for &(x, y) in &truth {
        let best = found
            .iter()
            .map(|c| ((c.x_px - x).powi(2) + (c.y_px - y).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min);
        worst = worst.max(best);
        sq += best * best;
    }
    for c in &found {
        let frac = f64::from(c.sum) / photons;
        assert!((0.85..1.05).contains(&frac), "window sum fraction {frac}");
        assert!((f64::from(c.background) / bg - 1.0).abs() < 0.05);
        assert!((f64::from(c.noise) / bg.sqrt() - 1.0).abs() < 0.05);
    }
    let rms = (sq / truth.len() as f64).sqrt();
    eprintln!("gaussian spots: centroid error max {worst:.4} px, rms {rms:.4} px");
    assert!(worst < 0.15, "worst centroid error {worst}");
}

#[test]
fn few_false_positives_on_pure_noise() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (h, w) = (256, 256);
    let nd = Normal::new(100.0, 5.0).unwrap();
    let gauss = Array2::from_shape_fn((h, w), |_| nd.sample(&mut rng) as f32);
    let pois = poisson_noise(&Array2::from_elem((h, w), 100.0), &mut rng);
    // Spatially correlated noise (3×3 box filter of white noise), as after deconvolution.
    let white = Array2::from_shape_fn((h + 2, w + 2), |_| nd.sample(&mut rng) as f32);
    let corr = Array2::from_shape_fn((h, w), |(r, c)| {
        let mut s = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                s += white[[r + i, c + j]];
            }
        }
        s / 3.0
    });
    let p5 = DetectParams::default();
    let p3 = DetectParams {
        threshold_sigma: 3.0,
        min_separation_px: 1,
        border_px: 0,
        ..DetectParams::default()
    };
    let mut det = Detector::new();
    for (name, img) in [
        ("gaussian", &gauss),
        ("poisson", &pois),
        ("correlated", &corr),
    ] {
        let (b, s) = det.background_noise(img.view());
        eprintln!("pure {name} noise: background {b:.3}, noise {s:.4}");
        let n5 = det.candidates(img.view(), &p5).len();
        let n3 = det.candidates(img.view(), &p3).len();
        eprintln!("pure {name} noise 256²: {n5} candidates at 5σ, {n3} local maxima at 3σ");
        assert!(n5 <= 2, "{name}: {n5} false positives at 5σ");
        // P(>3σ) · 65536 ≈ 88 pixels, most of them local maxima for white noise: this fails if the
        // noise estimate were inflated (then the 5σ test above would be vacuous).
        if name != "correlated" {
            assert!((40..=140).contains(&n3), "{name}: {n3} maxima at 3σ");
        } else {
            assert!((5..=140).contains(&n3), "{name}: {n3} maxima at 3σ");
        }
    }
}

#[test]
fn close_spots_merge_separated_spots_split() {
    let params = DetectParams {
        min_separation_px: 4,
        ..DetectParams::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let nd = Normal::new(0.0, 1.0).unwrap();
    for (dist, expect) in [(2.0, 1usize), (3.0, 1), (5.0, 2), (7.0, 2)] {
        let mut mean = Array2::<f64>::zeros((48, 48));
        add_spot(&mut mean, 20.5, 24.5, 0.7, 400.0);
        add_spot(&mut mean, 20.5 + dist, 24.5, 0.7, 300.0);
        let img = mean.mapv(|v| (v + 10.0 + nd.sample(&mut rng)) as f32);
        let found = candidates(img.view(), &params);
        assert_eq!(found.len(), expect, "distance {dist}: {found:?}");
        // The brighter spot always survives.
        assert!(
            found.iter().any(|c| (c.row, c.col) == (24, 20)),
            "{found:?}"
        );
    }
}

#[test]
fn border_exclusion() {
    let mut mean = Array2::<f64>::from_elem((64, 64), 5.0);
    add_spot(&mut mean, 30.5, 1.5, 0.7, 500.0); // peak pixel row 1
    add_spot(&mut mean, 62.5, 30.5, 0.7, 500.0); // peak pixel col 62
    add_spot(&mut mean, 3.5, 40.5, 0.7, 500.0); // peak pixel col 3
    add_spot(&mut mean, 30.5, 30.5, 0.7, 500.0);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let nd = Normal::new(0.0, 0.5).unwrap();
    let img = mean.mapv(|v| (v + nd.sample(&mut rng)) as f32);
    let pos = |p: &DetectParams| {
        let mut v: Vec<_> = candidates(img.view(), p)
            .iter()
            .map(|c| (c.row, c.col))
            .collect();
        v.sort_unstable();
        v
    };
    let p = |border_px| DetectParams {
        border_px,
        ..DetectParams::default()
    };
    let all = vec![(1, 30), (30, 30), (30, 62), (40, 3)];
    assert_eq!(pos(&p(0)), all);
    assert_eq!(pos(&p(1)), all);
    // Row 1 and col 62 both have one pixel between them and the edge: excluded from border 2 on.
    assert_eq!(pos(&p(2)), vec![(30, 30), (40, 3)]);
    assert_eq!(pos(&p(3)), vec![(30, 30), (40, 3)]); // col 3 is kept up to border 3
    assert_eq!(pos(&p(4)), vec![(30, 30)]);
}

#[test]
fn background_and_noise_estimates() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (h, w) = (128, 128);
    // Gaussian noise with a few bright spots.
    let nd = Normal::new(50.0, 3.0).unwrap();
    let mut mean = Array2::<f64>::zeros((h, w));
    for k in 0..12 {
        add_spot(
            &mut mean,
            10.5 + 9.0 * k as f64,
            15.0 + 8.0 * k as f64,
            1.2,
            2000.0,
        );
    }
    let img = Array2::from_shape_fn((h, w), |(r, c)| (mean[[r, c]] + nd.sample(&mut rng)) as f32);
    let (b, s) = estimate_background_noise(img.view());
    eprintln!("gaussian N(50, 3²) + spots: background {b:.3}, noise {s:.4}");
    assert!(
        (b / 50.0 - 1.0).abs() < 0.05 && (s / 3.0 - 1.0).abs() < 0.05,
        "{b} {s}"
    );
    // Poisson backgrounds, including low, quantised counts where a median would be off.
    for lam in [4.3, 10.5, 25.7, 100.0] {
        let mut m = Array2::from_elem((h, w), lam);
        for k in 0..8 {
            add_spot(&mut m, 12.5 + 14.0 * k as f64, 64.5, 1.0, 50.0 * lam);
        }
        let img = poisson_noise(&m, &mut rng);
        let (b, s) = estimate_background_noise(img.view());
        let (eb, es) = (f64::from(b) / lam - 1.0, f64::from(s) / lam.sqrt() - 1.0);
        eprintln!("poisson λ={lam}: background {b:.3} ({eb:+.3}), noise {s:.3} ({es:+.3})");
        assert!(eb.abs() < 0.05 && es.abs() < 0.05, "λ={lam}: {b} {s}");
    }
    // Degenerate inputs.
    assert_eq!(
        estimate_background_noise(Array2::<f32>::zeros((0, 4)).view()),
        (0.0, 0.0)
    );
    assert_eq!(
        estimate_background_noise(Array2::from_elem((4, 4), 7.0f32).view()),
        (7.0, 0.0)
    );
    assert_eq!(
        estimate_background_noise(Array2::from_elem((4, 4), f32::NAN).view()),
        (0.0, 0.0)
    );
    // More than half equal (MAD = 0): falls back to moments and still finds the spread.
    let mut half = Array2::from_elem((20, 20), 3.0f32);
    for (i, v) in half.iter_mut().enumerate().take(150) {
        *v = if i % 2 == 0 { 2.0 } else { 4.0 };
    }
    let (b, s) = estimate_background_noise(half.view());
    assert!((b - 3.0).abs() < 1e-5 && s > 0.5 && s < 0.8, "{b} {s}");
}

#[test]
fn non_finite_pixels_are_ignored() {
    let mut mean = Array2::<f64>::from_elem((40, 40), 10.0);
    add_spot(&mut mean, 20.5, 20.5, 0.8, 500.0);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let nd = Normal::new(0.0, 1.0).unwrap();
    let clean = mean.mapv(|v| (v + nd.sample(&mut rng)) as f32);
    let mut img = clean.clone();
    img[[5, 5]] = f32::INFINITY;
    img[[30, 8]] = f32::NAN;
    img[[21, 20]] = f32::NAN; // inside the spot's window
    img[[10, 30]] = f32::NEG_INFINITY;
    let found = candidates(img.view(), &DetectParams::default());
    assert_eq!(found.len(), 1, "{found:?}");
    assert_eq!((found[0].row, found[0].col), (20, 20));
    assert!((found[0].x_px - 20.5).abs() < 0.2 && (found[0].y_px - 20.5).abs() < 0.3);
    let (b0, s0) = estimate_background_noise(clean.view());
    let (b1, s1) = estimate_background_noise(img.view());
    assert!((b0 - b1).abs() < 0.02 && (s0 - s1).abs() < 0.02);
    assert!(found[0].sum.is_finite());
}

#[test]
fn ties_and_centroid_convention() {
    // A symmetric 3×3 spot centred on pixel (10, 20): centroid exactly at its centre (20.5, 10.5).
    let mut img = Array2::<f32>::zeros((32, 40));
    for (dr, dc, v) in [
        (0, 0, 9.0),
        (-1, 0, 3.0),
        (1, 0, 3.0),
        (0, -1, 3.0),
        (0, 1, 3.0),
    ] {
        img[[(10 + dr) as usize, (20 + dc) as usize]] = v;
    }
    for (dr, dc) in [(-1, -1), (-1, 1), (1, -1), (1, 1)] {
        img[[(10 + dr) as usize, (20 + dc) as usize]] = 1.0;
    }
    // Flat two-pixel top: exactly one candidate, the first in raster order, even without NMS.
    img[[5, 7]] = 6.0;
    img[[5, 8]] = 6.0;
    let params = DetectParams {
        min_separation_px: 0,
        ..DetectParams::default()
    };
    let found = candidates(img.view(), &params);
    assert_eq!(found.len(), 2, "{found:?}");
    assert_eq!((found[0].row, found[0].col), (10, 20)); // brightest first
    assert!((found[0].x_px - 20.5).abs() < 1e-12 && (found[0].y_px - 10.5).abs() < 1e-12);
    assert!((found[0].sum - 25.0).abs() < 1e-4 && found[0].peak == 9.0);
    assert_eq!((found[1].row, found[1].col), (5, 7));
    assert!((found[1].x_px - 8.0).abs() < 1e-12 && (found[1].y_px - 5.5).abs() < 1e-12);
}

#[test]
fn detector_reuse_and_parameter_validation() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let nd = Normal::new(0.0, 1.0).unwrap();
    let mut det = Detector::new();
    let mut buf = Vec::new();
    for (h, w) in [(64, 80), (30, 30), (64, 80)] {
        let mut mean = Array2::<f64>::from_elem((h, w), 10.0);
        add_spot(&mut mean, 15.3, 12.8, 1.0, 800.0);
        let img = mean.mapv(|v| (v + nd.sample(&mut rng)) as f32);
        let p = DetectParams::default();
        det.candidates_into(img.view(), &p, &mut buf);
        assert_eq!(buf, candidates(img.view(), &p));
        assert_eq!(buf.len(), 1);
    }
    assert!(DetectParams::default().validate().is_ok());
    let bad = DetectParams {
        threshold_sigma: f64::NAN,
        ..DetectParams::default()
    };
    assert!(bad.validate().is_err());
    let img = Array2::<f32>::from_elem((8, 8), 1.0);
    assert!(candidates(img.view(), &bad).is_empty());
    let big = DetectParams {
        centroid_radius_px: MAX_WINDOW_PX + 1,
        ..DetectParams::default()
    };
    assert!(big.validate().is_err());
    assert!(candidates(
        Array2::<f32>::zeros((0, 0)).view(),
        &DetectParams::default()
    )
    .is_empty());
}
