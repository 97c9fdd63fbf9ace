//! Unit tests of the pipeline's parts: status codes, noise kernel, options, model check.

use ndarray::Array2;

use super::noise::NoiseKernel;
use super::*;
use crate::localize::fit::FitStatus;

/// The metadata's status list is the table's status enum: the codes the pipeline emits, with the
/// descriptions readers see, and the fitter's codes are the table's.
#[test]
fn status_codes_are_the_row_status_enum() {
    use crate::io::table::RowStatus;
    assert_eq!(
        status_codes_json(),
        serde_json::json!({
            "0": "converged",
            "1": "a fit hit the iteration limit",
            "5": "z clamped to the calibrated range",
            "6": "outside the channel map triangulation (affine used)",
            "7": "spline-MLE goodness-of-fit flag (deviance or PSF scale)",
            "8": "spline-MLE failed (Gaussian estimate kept)",
        })
    );
    for f in [
        FitStatus::Converged,
        FitStatus::MaxIterations,
        FitStatus::Singular,
        FitStatus::OutOfWindow,
        FitStatus::InvalidInput,
    ] {
        let row = RowStatus::from_code(f.code()).expect("a row status per fit status");
        assert_eq!(row.code(), f.code());
    }
    assert_eq!(RowStatus::from_code(9), None);
    for (i, s) in RowStatus::ALL.iter().enumerate() {
        assert_eq!(usize::from(s.code()), i);
    }
}

/// The noise kernel's local mean is a weighted mean with weights summing to 1: a constant image gives the
/// constant everywhere (corners included, where taps fall outside and the weights are renormalised),
/// negative values count as 0, and an impulse is spread with total weight 1 over the positions that see it.
#[test]
fn noise_kernel_local_mean_is_a_normalised_weighted_mean() {
    let psf = Array2::from_shape_fn((15, 15), |(r, c)| {
        let (dy, dx) = (r as f64 - 7.0, c as f64 - 7.0);
        (-(dx * dx + 0.5 * dy * dy) / 8.0).exp() as f32
    });
    let k = NoiseKernel::new(&psf, (7.5, 7.5), 1e-2).expect("kernel");
    assert!(k.gain > 0.0 && k.rows.len() > 1);
    let total: f64 = k.weights.iter().sum();
    assert!((total - 1.0).abs() < 1e-12, "{total}");
    let (h, w) = (60usize, 70usize);
    let flat = Array2::from_elem((h, w), 7.25f32);
    for (r, c) in [(30, 35), (0, 0), (59, 69), (2, 68), (45, 1)] {
        let m = k.local_mean(&flat, r, c);
        assert!((m - 7.25).abs() < 1e-9, "({r}, {c}): {m}");
    }
    let neg = Array2::from_elem((h, w), -3.0f32);
    assert_eq!(k.local_mean(&neg, 30, 35), 0.0);
    let mut imp = Array2::<f32>::zeros((h, w));
    imp[(30, 35)] = 1.0;
    let spread: f64 = (0..h as i64)
        .flat_map(|r| (0..w as i64).map(move |c| (r, c)))
        .map(|(r, c)| k.local_mean(&imp, r, c))
        .sum();
    assert!((spread - 1.0).abs() < 1e-9, "{spread}");
    // Against the plain definition (every tap with a 2-D bounds test) on a random image, at positions
    // whose taps leave the image on each side.
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let img = Array2::from_shape_fn((h, w), |_| rng.gen_range(-2.0f32..10.0));
    let taps: Vec<(i64, i64, f64)> = k
        .rows
        .iter()
        .flat_map(|&(dr, dc0, start, len)| (0..len).map(move |j| (dr, dc0 + j as i64, start + j)))
        .map(|(dr, dc, i)| (dr, dc, k.weights[i]))
        .collect();
    for (r, c) in [
        (30, 35),
        (0, 0),
        (59, 69),
        (3, 66),
        (57, 2),
        (30, 0),
        (0, 35),
    ] {
        let (mut s, mut ws) = (0.0, 0.0);
        for &(dr, dc, wt) in &taps {
            let (rr, cc) = (r + dr, c + dc);
            if rr >= 0 && cc >= 0 && rr < h as i64 && cc < w as i64 {
                s += wt * f64::from(img[(rr as usize, cc as usize)].max(0.0));
                ws += wt;
            }
        }
        let m = k.local_mean(&img, r, c);
        assert!(
            (m - s / ws).abs() < 1e-9 * (s / ws),
            "({r}, {c}): {m} vs {}",
            s / ws
        );
    }
}

/// The spline-MLE options are checked with the other options (a clear input error, before any
/// calibration is loaded); the Gaussian method ignores them.
#[test]
fn spline_mle_options_are_validated_with_the_params() {
    let mut p = LocalizeParams::for_method(LocalizeMethod::SplineMle);
    assert!(p.validate().is_ok());
    p.mle.min_llr = -1.0;
    let e = p.validate().unwrap_err();
    assert!(
        matches!(&e, LocalizeError::Input(m) if m.contains("min_llr")),
        "{e}"
    );
    p.mle.min_llr = 36.0;
    p.mle.shape_gof_z = f64::NAN;
    assert!(p
        .validate()
        .unwrap_err()
        .to_string()
        .contains("shape_gof_z"));
    let g = LocalizeParams {
        mle: p.mle,
        ..LocalizeParams::default()
    };
    assert!(g.validate().is_ok());
}

#[test]
fn model_check_is_the_significance_of_the_mean_gof_z() {
    // Two frames' sums combine; z-scores 0, 1, 2, 3, 4 → mean 2, sd √2.5, t = 2 / (√2.5 / √5) = 2√2.
    let mut a = FrameStats::default();
    let mut b = FrameStats::default();
    for (s, v) in [(&mut a, [0.0, 1.0]), (&mut b, [2.0, 3.0])] {
        for z in v {
            s.gof_n += 1;
            s.gof_sum += z;
            s.gof_sum_sq += z * z;
        }
    }
    assert!(a.model_check().is_none(), "fewer than 3 rows");
    a.add(&b);
    a.gof_n += 1;
    a.gof_sum += 4.0;
    a.gof_sum_sq += 16.0;
    let m = a.model_check().expect("5 rows");
    assert_eq!(m.localizations, 5);
    assert!((m.mean_gof_z - 2.0).abs() < 1e-12);
    assert!((m.sd_gof_z - 2.5f64.sqrt()).abs() < 1e-12);
    assert!((m.t - 2.0 * 2.0f64.sqrt()).abs() < 1e-12);
    // 1000 rows with mean 0.3 and unit spread: t = 0.3·√1000.
    let n = 1000usize;
    let s = FrameStats {
        gof_n: n,
        gof_sum: 0.3 * n as f64,
        gof_sum_sq: (0.3 * 0.3 * n as f64) + (n as f64 - 1.0),
        ..FrameStats::default()
    };
    let m = s.model_check().expect("rows");
    assert!((m.sd_gof_z - 1.0).abs() < 1e-9 && (m.t - 0.3 * (n as f64).sqrt()).abs() < 1e-6);
}

#[test]
fn model_check_warns_only_when_the_misfit_is_large_and_significant() {
    let stats = |n: usize, mean: f64, shape_mean: f64| FrameStats {
        gof_n: n,
        gof_sum: mean * n as f64,
        gof_sum_sq: mean * mean * n as f64 + (n as f64 - 1.0),
        shape_n: n,
        shape_sum: shape_mean * n as f64,
        shape_sum_sq: shape_mean * shape_mean * n as f64 + (n as f64 - 1.0),
        ..FrameStats::default()
    };
    // Small misfit, highly significant: no warning (a good calibration's own imperfection).
    let m = stats(1000, 0.8, 0.1).model_check().expect("rows");
    assert!(m.warnings().is_empty(), "{:?}", m.warnings());
    // Large but from 3 spots (t = 2.5·√3 ≈ 4.3, below the bound): no warning.
    let m = stats(3, 2.5, 0.0).model_check().expect("rows");
    assert!(m.warnings().is_empty(), "{:?}", m.warnings());
    // Large and significant: one warning that says what to do and names the flagged rows.
    let m = stats(500, 3.0, 0.0).model_check().expect("rows");
    let w = m.warnings();
    assert_eq!(w.len(), 1, "{w:?}");
    assert!(
        w[0].contains("+3.00")
            && w[0].contains("ckm calibration show")
            && w[0].contains("status 7")
    );
    // Spots narrower than the model: the PSF-scale warning, in that direction.
    let m = stats(500, 0.0, -2.5).model_check().expect("rows");
    let w = m.warnings();
    assert_eq!(w.len(), 1, "{w:?}");
    assert!(w[0].contains("narrower"), "{w:?}");
    let m = stats(500, 2.5, 2.5).model_check().expect("rows");
    assert_eq!(m.warnings().len(), 2);
    assert!(m.warnings()[1].contains("wider"));
}
