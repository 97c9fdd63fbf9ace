//! Tests of scoring: known perturbations, offset removal, gating, the assignment against brute force, the
//! Kolmogorov distribution, repeat precision against closed forms and simulations, and ideal scores
//! against Monte Carlo.

use super::*;
use crate::io::table::{Localization, TruthRow};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn truth_at(frame: u32, x: f64, y: f64, z: f64) -> TruthRow {
    TruthRow {
        frame,
        x_nm: x,
        y_nm: y,
        z_nm: z,
        photons: 1000.0,
        background: 10.0,
    }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// 100 truth points in 10 frames on a 2 µm grid.
fn grid_truth() -> Vec<TruthRow> {
    (0..100u32)
        .map(|i| {
            let k = f64::from(i % 10);
            truth_at(
                i / 10,
                1000.0 + 2000.0 * k,
                500.0 + 2000.0 * k,
                -300.0 + 50.0 * k,
            )
        })
        .collect()
}

#[test]
fn score_with_known_perturbations() {
    let truth = grid_truth();
    // Every truth with i % 10 == 3 is missed; matched ones are offset by (5 ± 3, −3 ± 4, 20 ± 10), the
    // sign alternating over the matched ones; 7 spurious ones lie ≥ 1 µm from any truth.
    let mut found = Vec::new();
    let mut sign = 1.0;
    for (i, t) in truth.iter().enumerate() {
        if i % 10 == 3 {
            continue;
        }
        found.push(Localization::new(
            t.frame,
            t.x_nm + 5.0 + 3.0 * sign,
            t.y_nm - 3.0 + 4.0 * sign,
            t.z_nm + 20.0 + 10.0 * sign,
        ));
        sign = -sign;
    }
    for k in 0..7u32 {
        found.push(Localization::new(
            k,
            2000.0 + 2000.0 * f64::from(k),
            500.0,
            0.0,
        ));
    }
    let r = score(&truth, &found, &ScoreParams::default()).unwrap();
    assert_eq!((r.matched, r.n_truth, r.n_found), (90, 100, 97));
    assert_eq!((r.false_negatives, r.false_positives), (10, 7));
    let j = 100.0 * 90.0 / 107.0;
    assert!(close(r.jaccard, j, 1e-12), "{}", r.jaccard);
    assert!(close(r.recall, 90.0, 1e-12));
    assert!(close(r.precision, 100.0 * 90.0 / 97.0, 1e-12));
    // mean((5 ± 3)² + (−3 ± 4)²) = 34 + 25 = 59; mean((20 ± 10)²) = 500.
    assert!(
        close(r.rmse_lateral_nm, 59f64.sqrt(), 1e-9),
        "{}",
        r.rmse_lateral_nm
    );
    assert!(
        close(r.rmse_axial_nm, 500f64.sqrt(), 1e-9),
        "{}",
        r.rmse_axial_nm
    );
    assert!(
        close(r.bias_x_nm, 5.0, 1e-9)
            && close(r.bias_y_nm, -3.0, 1e-9)
            && close(r.bias_z_nm, 20.0, 1e-9)
    );
    let e_lat = 100.0 - ((100.0 - j).powi(2) + 59.0).sqrt();
    let e_ax = 100.0 - ((100.0 - j).powi(2) + 0.25 * 500.0).sqrt();
    assert!(close(r.efficiency_lateral, e_lat, 1e-9) && close(r.efficiency_axial, e_ax, 1e-9));
    // Pairs point at the right rows.
    for p in &r.pairs {
        assert!(p.truth % 10 != 3);
        assert_eq!(found[p.found].frame, truth[p.truth].frame);
        assert!((found[p.found].x_nm - truth[p.truth].x_nm - p.dx_nm).abs() < 1e-12);
    }
    assert_eq!(r.lateral_offset_nm, None);
    let text = r.to_text();
    assert!(text.contains("Jaccard 84.11 %"), "{text}");
    let v = serde_json::to_value(&r).unwrap();
    for key in [
        "jaccard",
        "recall",
        "precision",
        "rmse_lateral_nm",
        "rmse_axial_nm",
        "bias_x_nm",
        "bias_y_nm",
        "bias_z_nm",
        "efficiency_lateral",
        "efficiency_axial",
        "matched",
        "n_truth",
        "n_found",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert!(v.get("pairs").is_none());
}

#[test]
fn constant_lateral_offset_is_removed() {
    let truth = grid_truth();
    let mut sign = 1.0;
    let found: Vec<Localization> = truth
        .iter()
        .map(|t| {
            sign = -sign;
            Localization::new(
                t.frame,
                t.x_nm + 120.0 + 3.0 * sign,
                t.y_nm - 80.0 + 4.0 * sign,
                t.z_nm,
            )
        })
        .collect();
    let raw = score(&truth, &found, &ScoreParams::default()).unwrap();
    assert!(close(
        raw.rmse_lateral_nm,
        (120f64.powi(2) + 80f64.powi(2) + 25.0).sqrt(),
        1e-9
    ));
    let params = ScoreParams {
        remove_lateral_offset: true,
        ..ScoreParams::default()
    };
    let r = score(&truth, &found, &params).unwrap();
    assert_eq!(r.matched, 100);
    let [ox, oy] = r.lateral_offset_nm.unwrap();
    assert!(
        close(ox, 120.0, 1e-9) && close(oy, -80.0, 1e-9),
        "{ox} {oy}"
    );
    assert!(close(r.rmse_lateral_nm, 5.0, 1e-9), "{}", r.rmse_lateral_nm);
    assert!(close(r.bias_x_nm, 120.0, 1e-9));
}

#[test]
fn offset_removal_recovers_matches_lost_at_the_gate() {
    // Offset 230 nm with ±30 nm scatter: half the raw pairs are beyond 250 nm; after removing the offset
    // estimated from the other half, all match.
    let truth = grid_truth();
    let mut sign = 1.0;
    let found: Vec<Localization> = truth
        .iter()
        .map(|t| {
            sign = -sign;
            Localization::new(t.frame, t.x_nm + 230.0 + 30.0 * sign, t.y_nm, t.z_nm)
        })
        .collect();
    let raw = score(&truth, &found, &ScoreParams::default()).unwrap();
    assert_eq!(raw.matched, 50);
    let params = ScoreParams {
        remove_lateral_offset: true,
        ..ScoreParams::default()
    };
    let r = score(&truth, &found, &params).unwrap();
    assert_eq!(r.matched, 100);
    assert!(close(r.lateral_offset_nm.unwrap()[0], 230.0, 1e-9));
    assert!(close(r.rmse_lateral_nm, 30.0, 1e-9));
}

#[test]
fn gating_respects_lateral_axial_and_frame() {
    let truth: Vec<TruthRow> = (0..6).map(|f| truth_at(f, 0.0, 0.0, 0.0)).collect();
    let found = vec![
        Localization::new(0, 249.9, 0.0, 0.0),   // lateral inside
        Localization::new(1, 0.0, -250.1, 0.0),  // lateral outside
        Localization::new(2, 150.0, 199.0, 0.0), // hypot = 249.0: inside
        Localization::new(3, 0.0, 0.0, 499.0),   // axial inside
        Localization::new(4, 0.0, 0.0, -501.0),  // axial outside
        Localization::new(6, 0.0, 0.0, 0.0),     // wrong frame
    ];
    let r = score(&truth, &found, &ScoreParams::default()).unwrap();
    let matched: Vec<usize> = r.pairs.iter().map(|p| p.found).collect();
    assert_eq!(matched, vec![0, 2, 3]);
    let no_axial = ScoreParams {
        max_axial_nm: None,
        ..ScoreParams::default()
    };
    let r = score(&truth, &found, &no_axial).unwrap();
    let matched: Vec<usize> = r.pairs.iter().map(|p| p.found).collect();
    assert_eq!(matched, vec![0, 2, 3, 4]);
    for bad in [f64::NAN, 0.0, -1.0, f64::INFINITY] {
        let p = ScoreParams {
            max_lateral_nm: bad,
            ..ScoreParams::default()
        };
        assert!(matches!(
            score(&truth, &found, &p),
            Err(ScoreError::InvalidParameter { .. })
        ));
    }
    // Empty inputs: defined counts, undefined ratios.
    let r = score(&[], &[], &ScoreParams::default()).unwrap();
    assert!(r.jaccard.is_nan() && r.rmse_lateral_nm.is_nan() && r.matched == 0);
}

#[test]
fn assignment_maximises_matches_before_minimising_distance() {
    // Truth A at 0, B at 240; found P at 120, Q at −120. Greedy nearest gives A–P (or A–Q) and may leave
    // B alone; the optimum pairs B–P and A–Q.
    let truth = vec![truth_at(0, 0.0, 0.0, 0.0), truth_at(0, 240.0, 0.0, 0.0)];
    let found = vec![
        Localization::new(0, 120.0, 0.0, 0.0),
        Localization::new(0, -120.0, 0.0, 0.0),
    ];
    let r = score(&truth, &found, &ScoreParams::default()).unwrap();
    assert_eq!(r.matched, 2);
    let pairs: Vec<(usize, usize)> = r.pairs.iter().map(|p| (p.truth, p.found)).collect();
    assert_eq!(pairs, vec![(0, 1), (1, 0)]);
    // Among equal cardinalities the total distance is minimal: A at 0, B at 100; P at 10, Q at 90.
    let truth = vec![truth_at(0, 0.0, 0.0, 0.0), truth_at(0, 100.0, 0.0, 0.0)];
    let found = vec![
        Localization::new(0, 90.0, 0.0, 0.0),
        Localization::new(0, 10.0, 0.0, 0.0),
    ];
    let r = score(&truth, &found, &ScoreParams::default()).unwrap();
    let pairs: Vec<(usize, usize)> = r.pairs.iter().map(|p| (p.truth, p.found)).collect();
    assert_eq!(pairs, vec![(0, 1), (1, 0)]);
    assert!(close(r.rmse_lateral_nm, 10.0, 1e-12));
}

/// Minimum total cost over all injective assignments, by exhaustive search.
fn brute_force(cost: &[f64], rows: usize, cols: usize) -> f64 {
    fn rec(cost: &[f64], rows: usize, cols: usize, r: usize, used: &mut Vec<bool>) -> f64 {
        if r == rows {
            return 0.0;
        }
        let mut best = f64::INFINITY;
        // When rows > cols some rows stay unassigned; allow skipping if enough rows remain.
        let free_cols = used.iter().filter(|u| !**u).count();
        if rows - r > free_cols {
            best = best.min(rec(cost, rows, cols, r + 1, used));
        }
        for c in 0..cols {
            if !used[c] {
                used[c] = true;
                best = best.min(cost[r * cols + c] + rec(cost, rows, cols, r + 1, used));
                used[c] = false;
            }
        }
        best
    }
    rec(cost, rows, cols, 0, &mut vec![false; cols])
}

#[test]
fn hungarian_agrees_with_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut h = Hungarian::new();
    let mut assignment = Vec::new();
    for case in 0..300 {
        let rows = rng.gen_range(1..=6);
        let cols = rng.gen_range(1..=6);
        // Integer-valued costs make ties common, which exercises the degenerate paths.
        let cost: Vec<f64> = (0..rows * cols)
            .map(|_| {
                if case % 2 == 0 {
                    rng.gen_range(0..10) as f64
                } else {
                    rng.gen::<f64>() * 100.0
                }
            })
            .collect();
        let total = h.solve(&cost, rows, cols, &mut assignment).unwrap();
        let expected = brute_force(&cost, rows, cols);
        assert!(
            close(total, expected, 1e-9),
            "case {case}: {total} vs {expected}"
        );
        // The assignment is injective, of full size, and has the reported cost.
        let mut seen = vec![false; cols];
        let mut sum = 0.0;
        for (r, c) in assignment.iter().enumerate() {
            if let Some(c) = *c {
                assert!(!seen[c]);
                seen[c] = true;
                sum += cost[r * cols + c];
            }
        }
        assert_eq!(assignment.iter().flatten().count(), rows.min(cols));
        assert!(close(sum, total, 1e-9));
    }
    assert!(h.solve(&[1.0, 2.0], 2, 2, &mut assignment).is_err());
    assert!(h.solve(&[1.0, f64::NAN], 1, 2, &mut assignment).is_err());
}

#[test]
fn kolmogorov_distribution_and_ks_statistic() {
    // Q(λ) from the alternating series, to 1e-10, on both branches.
    for (l, q) in [
        (0.5, 0.963_945_243_664_875_1),
        (1.0, 0.269_999_671_677_354_56),
        (1.36, 0.049_485_876_755_377_876),
        (2.0, 0.000_670_925_255_779_695_3),
    ] {
        assert!(
            close(kolmogorov_sf(l), q, 1e-10),
            "Q({l}) = {}",
            kolmogorov_sf(l)
        );
    }
    assert_eq!(kolmogorov_sf(0.0), 1.0);
    // By hand: Φ(−1) = 0.158655, Φ(0) = 0.5, Φ(0.5) = 0.691462; n = 3;
    // D = max(1/3 − 0.1587, 0.1587, 2/3 − 0.5, 0.5 − 1/3, 1 − 0.6915, 0.6915 − 2/3) = 0.308538.
    let mut x = [0.5, -1.0, 0.0];
    let ks = ks_test_normal(&mut x);
    assert!(
        close(ks.statistic, 0.308_537_538_725_986_9, 1e-12),
        "{}",
        ks.statistic
    );
    // p = Q((√3 + 0.12 + 0.11/√3)·D).
    assert!(
        close(ks.p_value, 0.875_942_677_655_748_1, 1e-9),
        "{}",
        ks.p_value
    );
    assert_eq!(ks.n, 3);
    assert!(ks_test_normal(&mut []).statistic.is_nan());
    assert!(ks_test_normal(&mut [f64::NAN]).p_value.is_nan());
}

/// `n` beads spread over 2 mm × 2 mm in one frame, at z = k·1 µm ± 0.4 µm, k ∈ {−2, …, 2} (so the
/// default bins each hold one layer, away from the bin edges).
fn beads(n: usize, rng: &mut ChaCha8Rng) -> Vec<Localization> {
    (0..n)
        .map(|_| {
            Localization::new(
                0,
                rng.gen::<f64>() * 2e6,
                rng.gen::<f64>() * 2e6,
                1000.0 * f64::from(rng.gen_range(-2..=2)) + rng.gen_range(-400.0..400.0),
            )
        })
        .collect()
}

fn jitter(locs: &[Localization], sigma: [f64; 3], rng: &mut ChaCha8Rng) -> Vec<Localization> {
    let d: Vec<Normal<f64>> = sigma
        .iter()
        .map(|s| Normal::new(0.0, *s).unwrap())
        .collect();
    locs.iter()
        .map(|l| {
            let mut l = l.clone();
            l.x_nm += d[0].sample(rng);
            l.y_nm += d[1].sample(rng);
            l.z_nm += d[2].sample(rng);
            l
        })
        .collect()
}

#[test]
fn repeat_precision_closed_form() {
    // Three beads, differences x = 1, 3, 5 nm: σ = √(((1−3)² + 0 + (5−3)²)/(2·2)) = √2.
    let b: Vec<Localization> = (0..3)
        .map(|i| Localization::new(0, 1e4 * f64::from(i), 0.0, 100.0))
        .collect();
    let mut a = b.clone();
    for (l, e) in a.iter_mut().zip([1.0, 3.0, 5.0]) {
        l.x_nm += e;
        l.z_nm += 2.0 * e;
    }
    let r = repeat_precision(&a, &b, &PrecisionParams::default()).unwrap();
    assert_eq!(r.bins.len(), 1);
    let bin = &r.bins[0];
    assert_eq!((bin.n, bin.z_center_nm), (3, 0.0));
    assert!(close(bin.sigma_x_nm, 2f64.sqrt(), 1e-12) && close(bin.sigma_z_nm, 8f64.sqrt(), 1e-12));
    assert!(close(bin.sigma_y_nm, 0.0, 1e-12) && close(bin.mean_diff_x_nm, 3.0, 1e-12));
    assert!(bin.ks_y.p_value.is_nan());
    assert_eq!(
        r.pairs,
        vec![
            RepeatPair { a: 0, b: 0 },
            RepeatPair { a: 1, b: 1 },
            RepeatPair { a: 2, b: 2 }
        ]
    );
}

#[test]
fn repeat_precision_recovers_sigma_and_passes_ks_for_gaussian_errors() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let truth = beads(20_000, &mut rng);
    let sigma = [10.0, 15.0, 50.0];
    let mut a = jitter(&truth, sigma, &mut rng);
    let mut b = jitter(&truth, sigma, &mut rng);
    // Reported uncertainties: 2× too large in x, right in y, 2× too small in z.
    for l in a.iter_mut().chain(b.iter_mut()) {
        l.uncertainty_x_nm = 2.0 * sigma[0];
        l.uncertainty_y_nm = sigma[1];
        l.uncertainty_z_nm = 0.5 * sigma[2];
    }
    let r = repeat_precision(&a, &b, &PrecisionParams::default()).unwrap();
    assert!(r.n_pairs >= 19_990, "{}", r.n_pairs);
    for (got, want) in [
        (r.error_ratio_x, 0.5),
        (r.error_ratio_y, 1.0),
        (r.error_ratio_z, 2.0),
    ] {
        assert!(
            (got / want - 1.0).abs() < 0.03,
            "error ratio {got} vs {want}"
        );
    }
    let b0 = &r.bins[0];
    assert!((b0.uncertainty_x_nm / 20.0 - 1.0).abs() < 1e-12);
    assert!(
        (b0.error_ratio_z / 2.0 - 1.0).abs() < 0.06,
        "{}",
        b0.error_ratio_z
    );
    let centres: Vec<f64> = r.bins.iter().map(|b| b.z_center_nm).collect();
    assert_eq!(centres, vec![-2000.0, -1000.0, 0.0, 1000.0, 2000.0]);
    for bin in &r.bins {
        assert!(bin.n > 3500, "{}", bin.n);
        for (got, want) in [
            (bin.sigma_x_nm, sigma[0]),
            (bin.sigma_y_nm, sigma[1]),
            (bin.sigma_z_nm, sigma[2]),
        ] {
            assert!(
                (got / want - 1.0).abs() < 0.05,
                "bin {}: {got} vs {want}",
                bin.z_center_nm
            );
        }
        for ks in [bin.ks_x, bin.ks_y, bin.ks_z] {
            assert!(ks.p_value > 0.01, "bin {}: {ks:?}", bin.z_center_nm);
        }
    }
    for (got, want) in [
        (r.mean_sigma_x_nm, 10.0),
        (r.mean_sigma_y_nm, 15.0),
        (r.mean_sigma_z_nm, 50.0),
    ] {
        assert!((got / want - 1.0).abs() < 0.02, "{got} vs {want}");
    }
    let text = r.to_text();
    eprintln!("{text}");
    assert!(text.contains("mean over 5 bins"));
}

#[test]
fn ks_rejects_bimodal_errors() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let b = beads(2000, &mut rng);
    // x differences ±3σ + U(−σ/2, σ/2) (bimodal, σ = 10 nm); y and z differences Gaussian.
    let noise = Normal::new(0.0, 10.0).unwrap();
    let a: Vec<Localization> = b
        .iter()
        .map(|l| {
            let mut l = l.clone();
            let side = if rng.gen::<bool>() { 30.0 } else { -30.0 };
            l.x_nm += side + rng.gen_range(-5.0..5.0);
            l.y_nm += noise.sample(&mut rng);
            l.z_nm += noise.sample(&mut rng);
            l
        })
        .collect();
    let params = PrecisionParams {
        z_bin_nm: 10_000.0,
        ..PrecisionParams::default()
    };
    let r = repeat_precision(&a, &b, &params).unwrap();
    assert_eq!(r.bins.len(), 1);
    let bin = &r.bins[0];
    assert_eq!(bin.n, 2000);
    eprintln!("bimodal x: {:?}; gaussian y: {:?}", bin.ks_x, bin.ks_y);
    assert!(bin.ks_x.p_value < 1e-6, "{:?}", bin.ks_x);
    assert!(
        bin.ks_y.p_value > 0.01 && bin.ks_z.p_value > 0.01,
        "{:?} {:?}",
        bin.ks_y,
        bin.ks_z
    );
}

#[test]
fn pairing_is_mutual_and_alternate_frames_match_two_tables() {
    // Two A points near one B point: only the nearer pairs.
    let b = vec![Localization::new(0, 0.0, 0.0, 0.0)];
    let a = vec![
        Localization::new(0, 300.0, 0.0, 0.0),
        Localization::new(0, 0.0, 100.0, 0.0),
    ];
    let r = repeat_precision(&a, &b, &PrecisionParams::default()).unwrap();
    assert_eq!(r.pairs, vec![RepeatPair { a: 1, b: 0 }]);
    // Different frames do not pair unless asked.
    let c = vec![Localization::new(1, 0.0, 0.0, 0.0)];
    assert_eq!(
        repeat_precision(&a, &c, &PrecisionParams::default())
            .unwrap()
            .n_pairs,
        0
    );
    let any = PrecisionParams {
        frames: FramePairing::AnyFrame,
        ..PrecisionParams::default()
    };
    assert_eq!(repeat_precision(&a, &c, &any).unwrap().n_pairs, 1);

    // A z-stack of 4 depths recorded twice, interleaved as frames 2k, 2k+1.
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let base = beads(300, &mut rng);
    let (mut ta, mut tb, mut one) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..4u32 {
        let layer: Vec<Localization> = base
            .iter()
            .map(|l| Localization::new(k, l.x_nm, l.y_nm, f64::from(k) * 1000.0))
            .collect();
        let la = jitter(&layer, [10.0, 10.0, 40.0], &mut rng);
        let lb = jitter(&layer, [10.0, 10.0, 40.0], &mut rng);
        for (p, q) in la.iter().zip(&lb) {
            one.push(Localization {
                frame: 2 * k,
                ..p.clone()
            });
            one.push(Localization {
                frame: 2 * k + 1,
                ..q.clone()
            });
        }
        ta.extend(la);
        tb.extend(lb);
    }
    let two = repeat_precision(&ta, &tb, &PrecisionParams::default()).unwrap();
    let alt = repeat_precision_alternate_frames(&one, &PrecisionParams::default()).unwrap();
    assert_eq!(two.n_pairs, 1200);
    assert_eq!(alt.n_pairs, 1200);
    assert_eq!((alt.n_a, alt.n_b), (1200, 1200));
    // NaN uncertainties (none reported) compare unequal; compare the serialised bins (NaN → null).
    assert_eq!(
        serde_json::to_string(&two.bins).unwrap(),
        serde_json::to_string(&alt.bins).unwrap()
    );
    // Pair indices refer to the interleaved table: A even rows, B the following odd row.
    assert!(alt.pairs.iter().all(|p| p.a % 2 == 0 && p.b == p.a + 1));
    let bad = PrecisionParams {
        z_bin_nm: f64::NAN,
        ..PrecisionParams::default()
    };
    assert!(repeat_precision(&ta, &tb, &bad).is_err());
}

/// The ideal Jaccard equals the Monte-Carlo Jaccard of [`score`] on estimates drawn with the bound's
/// errors (σ growing as 1/√photons, some near the axial gate), and the closed form p/(2 − p).
#[test]
fn ideal_scores_match_monte_carlo_and_closed_form() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let bound = |photons: f64, _b: f64, _z: f64| {
        let k = (4000.0 / photons).sqrt();
        Some([30.0 * k, 40.0 * k, 220.0 * k])
    };
    let mut truth = Vec::new();
    for f in 0..400u32 {
        for j in 0..10 {
            let mut t = truth_at(f, 2000.0 + 3000.0 * f64::from(j), 5000.0, 0.0);
            t.photons = rng.gen_range(1000.0..5000.0);
            truth.push(t);
        }
    }
    let p = ScoreParams::default();
    let ideal = ideal_scores(&truth, &p, bound).unwrap();
    let found: Vec<Localization> = truth
        .iter()
        .map(|t| {
            let s = bound(t.photons, t.background, t.z_nm).unwrap();
            let n = |sd: f64, r: &mut ChaCha8Rng| Normal::new(0.0, sd).unwrap().sample(r);
            Localization::new(
                t.frame,
                t.x_nm + n(s[0], &mut rng),
                t.y_nm + n(s[1], &mut rng),
                t.z_nm + n(s[2], &mut rng),
            )
        })
        .collect();
    let mc = score(&truth, &found, &p).unwrap();
    assert!(ideal.jaccard < 95.0 && ideal.jaccard > 70.0, "{ideal:?}");
    assert!(
        (ideal.jaccard - mc.jaccard).abs() < 1.5,
        "ideal {} vs Monte Carlo {}",
        ideal.jaccard,
        mc.jaccard
    );
    assert_eq!(ideal.n_with_bound, truth.len());
    // One σ for all: J = p/(2 − p).
    let one = |_: f64, _: f64, _: f64| Some([100.0, 100.0, 400.0]);
    let q = gate_probability([100.0, 100.0, 400.0], 250.0, Some(500.0));
    let expect = 100.0 * q / (2.0 - q);
    let got = ideal_scores(&truth, &p, one).unwrap().jaccard;
    assert!((got - expect).abs() < 1e-9, "{got} vs {expect}");
    assert!(ideal_scores(&[], &p, one).is_err());
}
