//! Tests of pairing (against a naive reference) and of the affine estimate between channels.

use super::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Naive O(n·m) reference for mutual nearest neighbours (lowest index wins ties).
fn naive(a: &[(f64, f64)], b: &[(f64, f64)], max_d: f64) -> Vec<(usize, usize)> {
    let nn = |p: &(f64, f64), set: &[(f64, f64)]| {
        let mut best = (usize::MAX, f64::INFINITY);
        for (j, q) in set.iter().enumerate() {
            let d = (p.0 - q.0).hypot(p.1 - q.1);
            if d < best.1 {
                best = (j, d);
            }
        }
        best
    };
    let mut out = Vec::new();
    for (i, p) in a.iter().enumerate() {
        let (j, d) = nn(p, b);
        if j != usize::MAX && nn(&b[j], a).0 == i && d <= max_d {
            out.push((i, j));
        }
    }
    out
}

fn check_partition(p: &Pairing, na: usize, nb: usize) {
    let mut seen_a = vec![0; na];
    let mut seen_b = vec![0; nb];
    for &(i, j) in &p.pairs {
        seen_a[i] += 1;
        seen_b[j] += 1;
    }
    p.unpaired_a.iter().for_each(|&i| seen_a[i] += 1);
    p.unpaired_b.iter().for_each(|&j| seen_b[j] += 1);
    assert!(seen_a.iter().all(|&c| c == 1) && seen_b.iter().all(|&c| c == 1));
    assert!(p.pairs.windows(2).all(|w| w[0].0 < w[1].0));
    assert!(p.unpaired_a.windows(2).all(|w| w[0] < w[1]));
    assert!(p.unpaired_b.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn matches_naive_reference_on_random_sets() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut pairer = Pairer::new();
    for &(na, nb, maxd) in &[
        (200, 180, 3.0),
        (50, 300, 10.0),
        (1, 1, 1e9),
        (0, 5, 1.0),
        (400, 400, 0.7),
    ] {
        let a: Vec<(f64, f64)> = (0..na)
            .map(|_| (rng.gen_range(0.0..256.0), rng.gen_range(0.0..256.0)))
            .collect();
        let b: Vec<(f64, f64)> = (0..nb)
            .map(|_| (rng.gen_range(0.0..256.0), rng.gen_range(0.0..256.0)))
            .collect();
        let p = pairer.pair(&a, &b, maxd);
        assert_eq!(p.pairs, naive(&a, &b, maxd), "{na}×{nb}");
        check_partition(&p, na, nb);
        assert_eq!(p, mutual_nearest(&a, &b, maxd), "reused pairer differs");
    }
}

#[test]
fn crafted_cases() {
    // Simple one-to-one.
    let p = mutual_nearest(&[(0.0, 0.0), (10.0, 0.0)], &[(10.2, 0.1), (0.5, 0.0)], 1.0);
    assert_eq!(p.pairs, vec![(0, 1), (1, 0)]);
    // One b point nearest to two a points: only the closer a pairs, the other stays unpaired.
    let p = mutual_nearest(&[(0.0, 0.0), (1.0, 0.0)], &[(0.4, 0.0)], 5.0);
    assert_eq!(p.pairs, vec![(0, 0)]);
    assert_eq!(p.unpaired_a, vec![1]);
    // Chain a0 → b0 → a1: b0's nearest is a1, so a0 does not steal it.
    let p = mutual_nearest(&[(0.0, 0.0), (1.9, 0.0)], &[(1.0, 0.0)], 5.0);
    assert_eq!(p.pairs, vec![(1, 0)]);
    assert_eq!(p.unpaired_a, vec![0]);
    // Beyond max distance (inclusive limit).
    let (a, b) = ([(0.0, 0.0)], [(2.0, 0.0)]);
    assert!(mutual_nearest(&a, &b, 1.999).pairs.is_empty());
    assert_eq!(mutual_nearest(&a, &b, 2.0).pairs, vec![(0, 0)]);
    assert_eq!(mutual_nearest(&a, &b, f64::INFINITY).pairs, vec![(0, 0)]);
    assert!(mutual_nearest(&a, &b, f64::NAN).pairs.is_empty());
    assert!(mutual_nearest(&a, &b, -1.0).pairs.is_empty());
    // Exact tie: a0 is equidistant from b0 and b1; exactly one of them pairs, deterministically.
    let a = [(0.0, 0.0)];
    let b = [(-1.0, 0.0), (1.0, 0.0)];
    let p1 = mutual_nearest(&a, &b, 5.0);
    assert_eq!(p1.pairs.len(), 1);
    assert_eq!(p1.unpaired_b.len(), 1);
    assert_eq!(p1, mutual_nearest(&a, &b, 5.0));
    // Non-finite points are unpaired, the rest unaffected.
    let a = [(f64::NAN, 0.0), (5.0, 5.0), (f64::INFINITY, 1.0)];
    let b = [(5.1, 5.0), (0.0, f64::NAN)];
    let p = mutual_nearest(&a, &b, 1.0);
    assert_eq!(p.pairs, vec![(1, 0)]);
    assert_eq!(p.unpaired_a, vec![0, 2]);
    assert_eq!(p.unpaired_b, vec![1]);
    // Empty inputs.
    let p = mutual_nearest(&[], &[(1.0, 1.0)], 1.0);
    assert!(p.pairs.is_empty() && p.unpaired_b == vec![0]);
}

#[test]
fn many_shared_coordinates_do_not_panic() {
    // Pixel-centre candidates: 60 points in one column, and exact duplicates.
    let mut a: Vec<(f64, f64)> = (0..60).map(|k| (10.5, k as f64 + 0.5)).collect();
    let mut b: Vec<(f64, f64)> = (0..60).map(|k| (10.5, k as f64 + 0.7)).collect();
    a.extend(std::iter::repeat_n((100.5, 100.5), 40));
    b.push((100.5, 100.6));
    let p = mutual_nearest(&a, &b, 1.0);
    check_partition(&p, a.len(), b.len());
    assert_eq!(p.pairs.len(), 61);
    assert_eq!(&p.pairs[..60], &naive(&a, &b, 1.0)[..60]);
    // Column points pair with their shifted partners.
    assert!(p.pairs[..60].iter().all(|&(i, j)| i == j));
}

struct Scene {
    a: Vec<(f64, f64)>,
    b: Vec<(f64, f64)>,
    truth: Affine2,
    /// Exact true correspondences (emitters present in both sets).
    pairs: Vec<(usize, usize)>,
    /// Noise-free true emitter positions in channel a.
    emitters: Vec<(f64, f64)>,
}

fn scene(n: usize, truth: Affine2, seed: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 0.05).unwrap();
    let emitters: Vec<(f64, f64)> = (0..n)
        .map(|_| (rng.gen_range(0.0..256.0), rng.gen_range(0.0..256.0)))
        .collect();
    // 10 % missing from each set (different emitters), 10 % spurious in each set.
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(&mut rng);
    let n_miss = n / 10;
    let miss_a: Vec<usize> = idx[..n_miss].to_vec();
    let miss_b: Vec<usize> = idx[n_miss..2 * n_miss].to_vec();
    let mut a: Vec<((f64, f64), Option<usize>)> = Vec::new();
    let mut b: Vec<((f64, f64), Option<usize>)> = Vec::new();
    for (e, p) in emitters.iter().enumerate() {
        if !miss_a.contains(&e) {
            a.push((*p, Some(e)));
        }
        if !miss_b.contains(&e) {
            let (x, y) = truth.apply(p.0, p.1);
            b.push((
                (x + noise.sample(&mut rng), y + noise.sample(&mut rng)),
                Some(e),
            ));
        }
    }
    for _ in 0..n / 10 {
        a.push(((rng.gen_range(0.0..256.0), rng.gen_range(0.0..256.0)), None));
        let (x, y) = truth.apply(rng.gen_range(0.0..256.0), rng.gen_range(0.0..256.0));
        b.push(((x, y), None));
    }
    a.shuffle(&mut rng);
    b.shuffle(&mut rng);
    let mut pairs = Vec::new();
    for (i, (_, ea)) in a.iter().enumerate() {
        if let Some(ea) = ea {
            if let Some(j) = b.iter().position(|(_, eb)| eb == &Some(*ea)) {
                pairs.push((i, j));
            }
        }
    }
    Scene {
        a: a.iter().map(|p| p.0).collect(),
        b: b.iter().map(|p| p.0).collect(),
        truth,
        pairs,
        emitters,
    }
}

fn rms_error(est: &Affine2, s: &Scene) -> f64 {
    let sum: f64 = s
        .emitters
        .iter()
        .map(|p| {
            let (u, v) = est.apply(p.0, p.1);
            let (x, y) = s.truth.apply(p.0, p.1);
            (u - x).powi(2) + (v - y).powi(2)
        })
        .sum();
    (sum / s.emitters.len() as f64).sqrt()
}

#[test]
fn estimate_affine_recovers_side_by_side_channels() {
    let truth = Affine2::from_parts(1f64.to_radians(), 0.98, 0.0, 130.0, -7.0);
    for (n, seed) in [(50, 1u64), (120, 2), (200, 3)] {
        let s = scene(n, truth, seed);
        let (est, pairing) = estimate_affine(&s.a, &s.b, &EstimateOptions::default()).unwrap();
        let err = rms_error(&est, &s);
        eprintln!(
            "n={n}: rms error {err:.4} px, {} pairs (true {}), rot {:.4}°, scale {:.5}",
            pairing.pairs.len(),
            s.pairs.len(),
            est.rotation_rad().to_degrees(),
            est.mean_scale()
        );
        assert!(err < 0.02, "n={n}: rms {err}");
        assert_eq!(pairing.pairs, s.pairs, "n={n}: pairs differ");
        // With the right pairs, the result is the least-squares fit an oracle would compute.
        let src: Vec<_> = s.pairs.iter().map(|&(i, _)| s.a[i]).collect();
        let dst: Vec<_> = s.pairs.iter().map(|&(_, j)| s.b[j]).collect();
        let oracle = Affine2::fit(&src, &dst).unwrap();
        for r in 0..2 {
            for c in 0..3 {
                assert!((est.m[r][c] - oracle.m[r][c]).abs() < 1e-9);
            }
        }
        check_partition(&pairing, s.a.len(), s.b.len());
    }
}

#[test]
fn estimate_affine_other_geometries() {
    // Rotation and scale near the edges of the search range, translation bounded by the option.
    let truth = Affine2::from_parts(-2.6f64.to_radians(), 1.04, 0.003, -40.0, 300.0);
    let s = scene(150, truth, 7);
    let opts = EstimateOptions {
        max_translation_px: Some(400.0),
        ..Default::default()
    };
    let (est, pairing) = estimate_affine(&s.a, &s.b, &opts).unwrap();
    assert!(rms_error(&est, &s) < 0.02);
    assert_eq!(pairing.pairs, s.pairs);
    // A mirrored channel is found only when mirrors are allowed.
    let mirror = Affine2 {
        m: [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    };
    let truth = Affine2::from_parts(0.5f64.to_radians(), 1.01, 0.0, 520.0, 3.0).compose(&mirror);
    let s = scene(120, truth, 8);
    let opts = EstimateOptions {
        allow_mirror: true,
        ..Default::default()
    };
    let (est, pairing) = estimate_affine(&s.a, &s.b, &opts).unwrap();
    assert!(rms_error(&est, &s) < 0.02);
    assert_eq!(pairing.pairs, s.pairs);
    assert!(matches!(
        estimate_affine(&s.a, &s.b, &EstimateOptions::default()),
        Err(PairError::NotEnoughPairs { .. })
    ));
}

#[test]
fn estimate_affine_rejects_bad_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut pts = |n: usize| -> Vec<(f64, f64)> {
        (0..n)
            .map(|_| (rng.gen_range(0.0..256.0), rng.gen_range(0.0..256.0)))
            .collect()
    };
    // Unrelated point clouds do not register.
    let (a, b) = (pts(100), pts(100));
    assert!(matches!(
        estimate_affine(&a, &b, &EstimateOptions::default()),
        Err(PairError::NotEnoughPairs { .. })
    ));
    let two = pts(2);
    assert!(matches!(
        estimate_affine(&two, &a, &EstimateOptions::default()),
        Err(PairError::TooFewPoints { set: "a", count: 2 })
    ));
    let nan = vec![(f64::NAN, 1.0); 10];
    assert!(matches!(
        estimate_affine(&a, &nan, &EstimateOptions::default()),
        Err(PairError::TooFewPoints { set: "b", count: 0 })
    ));
    let same = vec![(3.0, 3.0); 10];
    assert_eq!(
        estimate_affine(&same, &a, &EstimateOptions::default()).unwrap_err(),
        PairError::Degenerate
    );
    for opts in [
        EstimateOptions {
            scale_range: (1.05, 0.95),
            ..Default::default()
        },
        EstimateOptions {
            max_rotation_deg: f64::NAN,
            ..Default::default()
        },
        EstimateOptions {
            coarse_bin_px: 0.0,
            ..Default::default()
        },
        EstimateOptions {
            max_translation_px: Some(-1.0),
            ..Default::default()
        },
    ] {
        assert!(matches!(
            estimate_affine(&a, &a, &opts),
            Err(PairError::InvalidOption { .. })
        ));
    }
}
