//! Tests of the fitter that are not specific to one model, and helpers shared by the model tests.

use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson};

/// Noise-free window of `model` at `params` (row-major, f32).
pub(crate) fn render<M: FitModel<N>, const N: usize>(
    model: &M,
    params: &[f64; N],
    width: usize,
    height: usize,
) -> Vec<f32> {
    let mut g = [0.0; N];
    (0..width * height)
        .map(|i| {
            let (x, y) = ((i % width) as f64 + 0.5, (i / width) as f64 + 0.5);
            model.value_and_gradient(params, x, y, &mut g) as f32
        })
        .collect()
}

/// Poisson-noise window with expectation `model(params)`.
fn render_poisson<M: FitModel<N>, const N: usize>(
    model: &M,
    params: &[f64; N],
    size: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    render(model, params, size, size)
        .into_iter()
        .map(|mu| Poisson::new(f64::from(mu)).map_or(0.0, |p| p.sample(rng)) as f32)
        .collect()
}

/// Analytic gradient vs central finite differences at every pixel of a `width × height` window. Each
/// derivative must agree to 1e-6 relative to the largest magnitude of that derivative over the window.
pub(crate) fn check_jacobian<M: FitModel<N>, const N: usize>(
    model: &M,
    params: &[f64; N],
    width: usize,
    height: usize,
) {
    let mut analytic = vec![[0.0; N]; width * height];
    let mut numeric = vec![[0.0; N]; width * height];
    let mut scratch = [0.0; N];
    for i in 0..width * height {
        let (x, y) = ((i % width) as f64 + 0.5, (i / width) as f64 + 0.5);
        let v = model.value_and_gradient(params, x, y, &mut analytic[i]);
        assert!(v.is_finite());
        for k in 0..N {
            let h = 1e-5 * params[k].abs().max(1.0);
            let (mut pp, mut pm) = (*params, *params);
            pp[k] += h;
            pm[k] -= h;
            let fp = model.value_and_gradient(&pp, x, y, &mut scratch);
            let fm = model.value_and_gradient(&pm, x, y, &mut scratch);
            numeric[i][k] = (fp - fm) / (2.0 * h);
        }
    }
    for k in 0..N {
        let scale = analytic.iter().map(|g| g[k].abs()).fold(0.0, f64::max);
        assert!(
            scale > 0.0,
            "derivative {} vanishes everywhere",
            M::PARAM_NAMES[k]
        );
        for i in 0..width * height {
            let err = (analytic[i][k] - numeric[i][k]).abs();
            assert!(
                err <= 1e-6 * scale,
                "d/d{} at pixel {i}: analytic {} vs numeric {} (params {params:?})",
                M::PARAM_NAMES[k],
                analytic[i][k],
                numeric[i][k]
            );
        }
    }
}

/// The vectorised window kernel must reproduce the point-wise model (values and all Jacobian planes).
pub(crate) fn check_window_matches_pointwise<M: FitModel<N>, const N: usize>(
    model: &M,
    params: &[f64; N],
    width: usize,
    height: usize,
) {
    let grid = PixelGrid::new(width, height);
    let n = grid.len();
    let stride = grid.stride();
    let mut values = vec![f64::NAN; stride];
    let mut jac = vec![f64::NAN; N * stride];
    model.evaluate_window(params, &grid, &mut values, &mut jac);
    let mut g = [0.0; N];
    for i in 0..n {
        let v = model.value_and_gradient(params, grid.x()[i], grid.y()[i], &mut g);
        assert!(
            (values[i] - v).abs() <= 1e-13 * v.abs().max(1.0),
            "value at {i}"
        );
        for k in 0..N {
            let want = g[k];
            let got = jac[k * stride + i];
            assert!(
                (got - want).abs() <= 1e-13 * want.abs().max(1e-3),
                "d/dp{k} at {i}: {got} vs {want}"
            );
        }
    }
}

/// Fit a noise-free render of `truth` with both objectives from the model's own initial guess: converged,
/// position within 1e-6 px and all parameters within 1e-5 relative.
pub(crate) fn check_noise_free<M: FitModel<N> + Clone, const N: usize>(
    model: &M,
    truth: &[f64; N],
    width: usize,
    height: usize,
) {
    let window = render(model, truth, width, height);
    for objective in [Objective::LeastSquares, Objective::PoissonMle] {
        let opts = FitOptions {
            objective,
            ..FitOptions::default()
        };
        let mut fitter = Fitter::new(model.clone(), opts).unwrap();
        let r = fitter.fit(&window, width, height, None);
        assert_eq!(
            r.status,
            FitStatus::Converged,
            "{objective:?} truth {truth:?}: {r:?}"
        );
        let (x, y) = model.position(&r.params);
        let (tx, ty) = model.position(truth);
        assert!(
            (x - tx).abs() < 1e-6 && (y - ty).abs() < 1e-6,
            "{objective:?}: position ({x}, {y}) vs ({tx}, {ty})"
        );
        for k in 0..N {
            assert!(
                (r.params[k] - truth[k]).abs() <= 1e-5 * truth[k].abs().max(1.0),
                "{objective:?}: {} = {} vs {}",
                M::PARAM_NAMES[k],
                r.params[k],
                truth[k]
            );
        }
    }
}

/// Summary of repeated noisy fits: bias, empirical std, mean reported std error, mean CRLB (x and y).
#[derive(Debug)]
struct Stats {
    bias: [f64; 2],
    std: [f64; 2],
    reported: [f64; 2],
    crlb: [f64; 2],
    converged: usize,
}

/// 2000 Poisson-noise spots (2000 photons, σ = 1.3 px, background 10 e⁻/px, 11×11 window, random
/// sub-pixel position) fitted with `opts`.
fn poisson_stats<M: FitModel<N> + Clone, const N: usize>(
    model: &M,
    make_truth: impl Fn(f64, f64) -> [f64; N],
    opts: FitOptions,
    seed: u64,
) -> Stats {
    let size = 11;
    let repeats = 2000;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut fitter = Fitter::new(model.clone(), opts).unwrap();
    let mut errs: Vec<[f64; 2]> = Vec::new();
    let (mut rep, mut cr) = ([0.0; 2], [0.0; 2]);
    for _ in 0..repeats {
        let x0 = 5.5 + rng.gen_range(-0.5..0.5);
        let y0 = 5.5 + rng.gen_range(-0.5..0.5);
        let truth = make_truth(x0, y0);
        let win = render_poisson(model, &truth, size, &mut rng);
        let r = fitter.fit(&win, size, size, None);
        if r.status != FitStatus::Converged {
            continue;
        }
        let (x, y) = model.position(&r.params);
        errs.push([x - x0, y - y0]);
        let fisher = fisher_poisson(model, &truth, size, size, 0.0).unwrap();
        let bound = crlb(&fisher).unwrap();
        for a in 0..2 {
            rep[a] += r.std_errors[a];
            cr[a] += bound[a];
        }
    }
    let m = errs.len() as f64;
    let mut stats = Stats {
        bias: [0.0; 2],
        std: [0.0; 2],
        reported: rep.map(|v| v / m),
        crlb: cr.map(|v| v / m),
        converged: errs.len(),
    };
    for a in 0..2 {
        let mean = errs.iter().map(|e| e[a]).sum::<f64>() / m;
        let var = errs.iter().map(|e| (e[a] - mean).powi(2)).sum::<f64>() / (m - 1.0);
        stats.bias[a] = mean;
        stats.std[a] = var.sqrt();
    }
    stats
}

fn assert_stats(label: &str, s: &Stats, check_crlb: bool) {
    eprintln!("{label}: {s:?}");
    assert!(
        s.converged >= 1980,
        "{label}: only {} of 2000 converged",
        s.converged
    );
    for a in 0..2 {
        assert!(s.bias[a].abs() < 0.02, "{label}: bias {:?}", s.bias);
        let ratio = s.std[a] / s.reported[a];
        assert!(
            (ratio - 1.0).abs() < 0.10,
            "{label}: empirical std / reported = {ratio}"
        );
        if check_crlb {
            let ratio = s.std[a] / s.crlb[a];
            assert!(
                (ratio - 1.0).abs() < 0.15,
                "{label}: empirical std / CRLB = {ratio}"
            );
        }
    }
}

/// Amplitude of a point-sampled Gaussian holding `photons` (continuous normalisation).
fn amplitude(photons: f64, sx: f64, sy: f64) -> f64 {
    photons / (2.0 * std::f64::consts::PI * sx * sy)
}

#[test]
fn poisson_noise_statistics_least_squares() {
    let model = EllipticalGaussian::new(0.5).unwrap();
    let a = amplitude(2000.0, 1.3, 1.3);
    let truth = |x, y| [x, y, 1.3, 1.3, a, 10.0];
    let s = poisson_stats(&model, truth, FitOptions::default(), 101);
    assert_stats("LS elliptical (sandwich errors)", &s, false);
    // LS is less efficient than MLE under photon noise, but not by much at this signal.
    assert!(s.std[0] > 0.98 * s.crlb[0] && s.std[0] < 1.3 * s.crlb[0]);
    // Same noise, same fits: the homoscedastic formula underestimates the position error ≈ 2×.
    let opts = FitOptions {
        ls_errors: LsErrorModel::Homoscedastic,
        ..FitOptions::default()
    };
    let h = poisson_stats(&model, truth, opts, 101);
    eprintln!("LS elliptical (homoscedastic errors): {h:?}");
    assert_eq!(h.std, s.std);
    let ratio = h.std[0] / h.reported[0];
    assert!(ratio > 1.5 && ratio < 2.5, "{ratio}");
}

#[test]
fn poisson_noise_statistics_mle() {
    let model = EllipticalGaussian::new(0.0).unwrap();
    let a = amplitude(2000.0, 1.3, 1.3);
    let mle = FitOptions {
        objective: Objective::PoissonMle,
        ..FitOptions::default()
    };
    let s = poisson_stats(&model, |x, y| [x, y, 1.3, 1.3, a, 10.0], mle, 102);
    assert_stats("MLE elliptical", &s, true);
    let s = poisson_stats(&SymmetricGaussian, |x, y| [x, y, 1.3, a, 10.0], mle, 103);
    assert_stats("MLE symmetric", &s, true);
}

/// Independent Fisher matrix: central-difference derivatives of the point-wise model, summed naively.
fn numeric_fisher<M: FitModel<N>, const N: usize>(
    model: &M,
    p: &[f64; N],
    size: usize,
    read_var: f64,
) -> [[f64; N]; N] {
    let mut f = [[0.0; N]; N];
    let mut g = [0.0; N];
    for r in 0..size {
        for c in 0..size {
            let (x, y) = (c as f64 + 0.5, r as f64 + 0.5);
            let mu = model.value_and_gradient(p, x, y, &mut g);
            let d: [f64; N] = std::array::from_fn(|k| {
                let h = 1e-6 * p[k].abs().max(1.0);
                let (mut pp, mut pm) = (*p, *p);
                pp[k] += h;
                pm[k] -= h;
                (model.value_and_gradient(&pp, x, y, &mut g)
                    - model.value_and_gradient(&pm, x, y, &mut g))
                    / (2.0 * h)
            });
            for k in 0..N {
                for l in 0..N {
                    f[k][l] += d[k] * d[l] / (mu + read_var);
                }
            }
        }
    }
    f
}

#[test]
fn fisher_matches_numeric_reference_and_continuous_limit() {
    let model = EllipticalGaussian::new(0.7).unwrap();
    let p = [4.8, 5.3, 1.6, 1.1, 150.0, 7.0];
    for read_var in [0.0, 2.25, 30.0] {
        let f = fisher_poisson(&model, &p, 11, 11, read_var).unwrap();
        let want = numeric_fisher(&model, &p, 11, read_var);
        for k in 0..6 {
            for l in 0..6 {
                let scale = (want[k][k] * want[l][l]).sqrt();
                assert!((f[k][l] - want[k][l]).abs() < 1e-6 * scale, "F[{k}][{l}]");
            }
        }
    }
    // Read noise only removes information.
    let f0 = crlb(&fisher_poisson(&model, &p, 11, 11, 0.0).unwrap()).unwrap();
    let f1 = crlb(&fisher_poisson(&model, &p, 11, 11, 4.0).unwrap()).unwrap();
    assert!(f1.iter().zip(&f0).all(|(a, b)| a > b));

    // Large photon count, negligible background, wide window, spot on a pixel centre: the x precision of
    // a Gaussian spot tends to σ/√N (no pixelation, no background; cross terms vanish by symmetry).
    let sigma = 2.0;
    let photons = 1.0e4;
    let a = amplitude(photons, sigma, sigma);
    let q = [15.5, 15.5, sigma, a, 1e-9];
    let bound = crlb(&fisher_poisson(&SymmetricGaussian, &q, 31, 31, 0.0).unwrap()).unwrap();
    let want = sigma / photons.sqrt();
    assert!(
        (bound[0] / want - 1.0).abs() < 2e-3,
        "{} vs {want}",
        bound[0]
    );
    assert!((bound[1] / want - 1.0).abs() < 2e-3);
}

#[test]
fn fisher_errors() {
    let model = SymmetricGaussian;
    let p = [4.0, 4.0, 1.0, 10.0, -20.0];
    assert!(matches!(
        fisher_poisson(&model, &p, 9, 9, 0.0),
        Err(FitError::NonPositiveMean { .. })
    ));
    assert!(matches!(
        fisher_poisson(&model, &[4.0, 4.0, 1.0, 10.0, 1.0], 0, 9, 0.0),
        Err(FitError::EmptyWindow { .. })
    ));
    assert!(fisher_poisson(&model, &[4.0, 4.0, 1.0, 10.0, 1.0], 9, 9, f64::NAN).is_err());
    // Amplitude 0 makes x, y, σ unidentifiable.
    let f = fisher_poisson(&model, &[4.0, 4.0, 1.0, 0.0, 1.0], 9, 9, 0.0).unwrap();
    assert!(matches!(crlb(&f), Err(FitError::Singular)));
}

/// Reported χ², deviance and LS standard errors equal independent recomputations at the fitted params.
#[test]
fn reported_chi2_and_std_errors_are_consistent() {
    let model = EllipticalGaussian::new(0.3).unwrap();
    let truth = [5.2, 4.9, 1.5, 1.2, amplitude(3000.0, 1.5, 1.2), 12.0];
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let win = render_poisson(&model, &truth, 11, &mut rng);
    let cases = [
        (Objective::LeastSquares, LsErrorModel::Homoscedastic),
        (Objective::LeastSquares, LsErrorModel::Sandwich),
        (Objective::PoissonMle, LsErrorModel::Sandwich),
    ];
    for (objective, ls_errors) in cases {
        let opts = FitOptions {
            objective,
            ls_errors,
            ..FitOptions::default()
        };
        let r = Fitter::new(model, opts).unwrap().fit(&win, 11, 11, None);
        assert_eq!(r.status, FitStatus::Converged);
        let mut g = [0.0; 6];
        let mut jtj = nalgebra::SMatrix::<f64, 6, 6>::zeros();
        let mut meat = nalgebra::SMatrix::<f64, 6, 6>::zeros();
        let mut chi2 = 0.0;
        for i in 0..121 {
            let (x, y) = ((i % 11) as f64 + 0.5, (i / 11) as f64 + 0.5);
            let mu = model.value_and_gradient(&r.params, x, y, &mut g);
            let d = f64::from(win[i]);
            let gv = nalgebra::SVector::<f64, 6>::from_column_slice(&g);
            match objective {
                Objective::LeastSquares => {
                    chi2 += (mu - d) * (mu - d);
                    jtj += gv * gv.transpose();
                }
                Objective::PoissonMle => {
                    chi2 += 2.0 * (mu - d)
                        - if d > 0.0 {
                            2.0 * d * (mu / d).ln()
                        } else {
                            0.0
                        };
                    jtj += gv * gv.transpose() / mu;
                }
            }
        }
        // Least squares runs the single-precision kernel (sums of f32 terms, ≈ 1e-7 relative).
        let (tol_chi2, tol_se) = match objective {
            Objective::LeastSquares => (1e-6, 1e-4),
            Objective::PoissonMle => (1e-9, 1e-6),
        };
        assert!(
            (r.chi2 - chi2).abs() < tol_chi2 * chi2,
            "{objective:?}: {} vs {chi2}",
            r.chi2
        );
        let inv = jtj.try_inverse().unwrap();
        // HC2 meat with leverages hᵢ = gᵢᵀ(JᵀJ)⁻¹gᵢ.
        for i in 0..121 {
            let (x, y) = ((i % 11) as f64 + 0.5, (i / 11) as f64 + 0.5);
            let r = model.value_and_gradient(&r.params, x, y, &mut g) - f64::from(win[i]);
            let gv = nalgebra::SVector::<f64, 6>::from_column_slice(&g);
            let lev = (gv.transpose() * inv * gv)[(0, 0)];
            meat += gv * gv.transpose() * (r * r / (1.0 - lev));
        }
        let cov = match (objective, ls_errors) {
            (Objective::LeastSquares, LsErrorModel::Homoscedastic) => inv * (chi2 / (121.0 - 6.0)),
            (Objective::LeastSquares, LsErrorModel::Sandwich) => inv * meat * inv,
            (Objective::PoissonMle, _) => inv,
        };
        for k in 0..6 {
            let want = cov[(k, k)].sqrt();
            assert!(
                (r.std_errors[k] - want).abs() < tol_se * want,
                "{objective:?} {ls_errors:?} se[{k}]: {} vs {want}",
                r.std_errors[k]
            );
        }
    }
}

#[test]
fn invalid_input_is_a_status_not_a_panic() {
    let model = EllipticalGaussian::new(0.0).unwrap();
    let truth = [4.5, 4.5, 1.3, 1.3, 100.0, 5.0];
    let good = render(&model, &truth, 9, 9);
    for objective in [Objective::LeastSquares, Objective::PoissonMle] {
        let opts = FitOptions {
            objective,
            ..FitOptions::default()
        };
        let mut f = Fitter::new(model, opts).unwrap();
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut w = good.clone();
            w[40] = bad;
            let r = f.fit(&w, 9, 9, None);
            assert_eq!(r.status, FitStatus::InvalidInput);
            assert_eq!(r.status.code(), 4);
            assert!(r.params[0].is_nan());
        }
        assert_eq!(f.fit(&good, 9, 8, None).status, FitStatus::InvalidInput);
        assert_eq!(f.fit(&good, 0, 9, None).status, FitStatus::InvalidInput);
        assert_eq!(f.fit(&[], 0, 0, None).status, FitStatus::InvalidInput);
        assert_eq!(
            f.fit(&good[..6], 2, 3, None).status,
            FitStatus::InvalidInput
        );
        assert_eq!(
            f.fit(&good, usize::MAX, 2, None).status,
            FitStatus::InvalidInput
        );
        let mut init = truth;
        init[2] = f64::NAN;
        assert_eq!(
            f.fit(&good, 9, 9, Some(&init)).status,
            FitStatus::InvalidInput
        );
        // The models' own guesses do not panic on inconsistent sizes either.
        assert!(model.initial_guess(&good, 0, 0)[0].is_nan());
        assert!(model.initial_guess(&good, 5, 5)[0].is_nan());
        assert!(SymmetricGaussian.initial_guess(&[], 3, 3)[0].is_nan());
        assert!(EllipticalGaussianFreeTheta.initial_guess(&good, 81, 0)[0].is_nan());
        // The fitter is still usable afterwards.
        let r = f.fit(&good, 9, 9, None);
        assert_eq!(r.status, FitStatus::Converged);
    }
}

#[test]
fn spots_outside_the_window_are_flagged() {
    let model = SymmetricGaussian;
    // Only the tail of a spot centred 4 px left of the window is visible.
    let truth = [-4.0, 4.5, 1.5, 500.0, 5.0];
    let win = render(&model, &truth, 9, 9);
    let r = Fitter::new(model, FitOptions::default())
        .unwrap()
        .fit(&win, 9, 9, None);
    assert_eq!(r.status, FitStatus::OutOfWindow, "{r:?}");
    assert_eq!(r.status.code(), 3);
    // Starting far outside with a spot inside: the position either comes back in or is flagged; starting
    // from a position 30 px away from any signal, it cannot come back.
    let inside = render(&model, &[4.5, 4.5, 1.3, 200.0, 5.0], 9, 9);
    let mut f = Fitter::new(model, FitOptions::default()).unwrap();
    let r = f.fit(&inside, 9, 9, Some(&[40.0, 4.5, 1.3, 200.0, 5.0]));
    assert_eq!(r.status, FitStatus::OutOfWindow, "{r:?}");
    // A spot 0.6 px beyond the border is still within the 1 px margin and converges.
    let edge = render(&model, &[-0.6, 4.5, 1.3, 200.0, 5.0], 9, 9);
    let r = f.fit(&edge, 9, 9, Some(&[0.5, 4.5, 1.3, 200.0, 5.0]));
    assert_eq!(r.status, FitStatus::Converged, "{r:?}");
    assert!((r.params[0] + 0.6).abs() < 1e-5);
}

#[test]
fn singular_and_max_iterations_statuses() {
    // A round spot fitted with a free angle from a round start: ∂μ/∂θ ≡ 0, so the Hessian is singular.
    let model = EllipticalGaussianFreeTheta;
    let truth = [4.5, 4.5, 1.3, 1.3, 100.0, 5.0, 0.0];
    let win = render(&model, &truth, 9, 9);
    let r = Fitter::new(model, FitOptions::default()).unwrap().fit(
        &win,
        9,
        9,
        Some(&[4.4, 4.6, 1.2, 1.2, 90.0, 6.0, 0.2]),
    );
    assert_eq!(r.status, FitStatus::Singular, "{r:?}");
    assert_eq!(r.status.code(), 2);
    assert!(r.std_errors.iter().all(|v| v.is_nan()));

    // One iteration from a poor start is not enough.
    let model = EllipticalGaussian::new(0.0).unwrap();
    let win = render(&model, &[4.5, 4.5, 1.3, 1.3, 100.0, 5.0], 9, 9);
    let opts = FitOptions {
        max_iterations: 1,
        ..FitOptions::default()
    };
    let r =
        Fitter::new(model, opts)
            .unwrap()
            .fit(&win, 9, 9, Some(&[3.5, 5.0, 2.0, 1.0, 50.0, 0.0]));
    assert_eq!(r.status, FitStatus::MaxIterations);
    assert_eq!(r.status.code(), 1);
    assert_eq!(r.iterations, 1);
}

#[test]
fn status_codes_round_trip() {
    for (code, s) in [
        (0, FitStatus::Converged),
        (1, FitStatus::MaxIterations),
        (2, FitStatus::Singular),
        (3, FitStatus::OutOfWindow),
        (4, FitStatus::InvalidInput),
    ] {
        assert_eq!(s.code(), code);
        assert_eq!(FitStatus::from_code(code), Some(s));
        assert_eq!(s.to_string(), s.name());
    }
    assert_eq!(FitStatus::from_code(5), None);
}

#[test]
fn options_are_validated() {
    let bad = [
        FitOptions {
            tolerance: -1.0,
            ..FitOptions::default()
        },
        FitOptions {
            tolerance: f64::NAN,
            ..FitOptions::default()
        },
        FitOptions {
            lambda_init: 0.0,
            ..FitOptions::default()
        },
    ];
    for o in bad {
        assert!(matches!(
            Fitter::new(SymmetricGaussian, o),
            Err(FitError::InvalidOptions(_))
        ));
        assert!(fit_batch(&SymmetricGaussian, &o, &[0.0; 25], 5, 1).is_err());
    }
    let parsed: FitOptions = serde_json::from_str(r#"{"objective": "poisson_mle"}"#).unwrap();
    assert_eq!(parsed.objective, Objective::PoissonMle);
    assert_eq!(parsed.max_iterations, 30);
    assert!(serde_json::from_str::<FitOptions>(r#"{"tolerence": 1e-3}"#).is_err());
}

#[test]
fn batch_matches_sequential_fits() {
    let model = EllipticalGaussian::new(0.4).unwrap();
    let size = 9;
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut rois = Vec::new();
    let mut inits = Vec::new();
    for k in 0..300 {
        let truth = [
            4.5 + rng.gen_range(-0.7..0.7),
            4.5 + rng.gen_range(-0.7..0.7),
            1.3,
            1.1,
            150.0,
            8.0,
        ];
        let mut win = render_poisson(&model, &truth, size, &mut rng);
        if k == 17 {
            win[3] = f32::NAN;
        }
        rois.extend_from_slice(&win);
        inits.push(truth);
    }
    for objective in [Objective::LeastSquares, Objective::PoissonMle] {
        let opts = FitOptions {
            objective,
            ..FitOptions::default()
        };
        let mut f = Fitter::new(model, opts).unwrap();
        let seq: Vec<_> = rois
            .chunks(size * size)
            .map(|w| f.fit(w, size, size, None))
            .collect();
        let seq_init: Vec<_> = rois
            .chunks(size * size)
            .zip(&inits)
            .map(|(w, p)| f.fit(w, size, size, Some(p)))
            .collect();
        for threads in [0, 1, 2] {
            let par = fit_batch(&model, &opts, &rois, size, threads).unwrap();
            assert_eq!(par.len(), 300);
            for (a, b) in par.iter().zip(&seq) {
                assert_eq!(a.status, b.status);
                assert_eq!(a.iterations, b.iterations);
                assert!(a
                    .params
                    .iter()
                    .zip(&b.params)
                    .all(|(x, y)| x == y || (x.is_nan() && y.is_nan())));
            }
            let par = fit_batch_with_init(&model, &opts, &rois, size, &inits, threads).unwrap();
            for (a, b) in par.iter().zip(&seq_init) {
                assert_eq!(a.status, b.status);
                assert_eq!(a.params[0].to_bits(), b.params[0].to_bits());
            }
        }
        assert_eq!(seq[17].status, FitStatus::InvalidInput);
        let ok = seq.iter().filter(|r| r.is_converged()).count();
        assert!(ok >= 295, "{ok} of 300 converged");
    }
    assert!(matches!(
        fit_batch(&model, &FitOptions::default(), &rois[..100], size, 1),
        Err(FitError::RoiLength { .. })
    ));
    assert!(matches!(
        fit_batch(&model, &FitOptions::default(), &rois, 0, 1),
        Err(FitError::RoiLength { .. })
    ));
    assert!(matches!(
        fit_batch(&model, &FitOptions::default(), &rois, usize::MAX, 1),
        Err(FitError::RoiLength { .. })
    ));
    assert!(matches!(
        fit_batch_with_init(&model, &FitOptions::default(), &rois, size, &inits[..5], 1),
        Err(FitError::InitCount { .. })
    ));
    assert!(fit_batch(&model, &FitOptions::default(), &[], size, 1)
        .unwrap()
        .is_empty());
}

/// The fitter reuses its buffers across windows of different shapes and models of different sizes.
#[test]
fn fitter_handles_changing_window_sizes() {
    let model = SymmetricGaussian;
    let mut f = Fitter::new(model, FitOptions::default()).unwrap();
    for (w, h) in [(9, 9), (7, 7), (11, 5), (9, 9), (13, 13)] {
        let truth = [w as f64 * 0.5 + 0.2, h as f64 * 0.5 - 0.1, 1.2, 100.0, 3.0];
        let r = f.fit(&render(&model, &truth, w, h), w, h, None);
        assert_eq!(r.status, FitStatus::Converged, "{w}×{h}");
        assert!((r.params[0] - truth[0]).abs() < 1e-6 && (r.params[1] - truth[1]).abs() < 1e-6);
    }
}

/// The default tolerance stops within a small fraction of the statistical error of the exact optimum
/// (found with a much tighter tolerance), for both objectives; and needs few iterations.
#[test]
fn default_tolerance_stops_close_to_the_optimum() {
    let model = EllipticalGaussian::new(0.5).unwrap();
    let a = amplitude(2000.0, 1.3, 1.3);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for objective in [Objective::LeastSquares, Objective::PoissonMle] {
        let loose = FitOptions {
            objective,
            ..FitOptions::default()
        };
        let tight = FitOptions {
            objective,
            tolerance: 1e-14,
            max_iterations: 200,
            ..FitOptions::default()
        };
        let mut f_loose = Fitter::new(model, loose).unwrap();
        let mut f_tight = Fitter::new(model, tight).unwrap();
        let (mut worst, mut iters) = (0.0f64, 0u32);
        for _ in 0..300 {
            let truth = [
                4.5 + rng.gen_range(-0.5..0.5),
                4.5 + rng.gen_range(-0.5..0.5),
                1.3,
                1.3,
                a,
                10.0,
            ];
            let win = render_poisson(&model, &truth, 9, &mut rng);
            let r = f_loose.fit(&win, 9, 9, None);
            let t = f_tight.fit(&win, 9, 9, None);
            assert_eq!(r.status, FitStatus::Converged);
            assert!(t.status == FitStatus::Converged, "{t:?}");
            for k in 0..2 {
                worst = worst.max((r.params[k] - t.params[k]).abs() / t.std_errors[k]);
            }
            iters += r.iterations;
        }
        let mean_iters = f64::from(iters) / 300.0;
        eprintln!("{objective:?}: worst |Δx|/se = {worst:e}, mean iterations {mean_iters}");
        assert!(worst < 0.02, "{objective:?}: {worst}");
        assert!(mean_iters < 6.0, "{objective:?}: {mean_iters}");
    }
}

/// The AVX2 instance returns the same fits as the portable one (positions, errors, status, iterations)
/// on noisy windows, for least squares and Poisson MLE, general and separable kernels.
#[test]
fn avx2_path_matches_portable() {
    let Some(avx2) = crate::util::simd::Avx2Fma::available() else {
        eprintln!("CPU without AVX2/FMA: only the portable path exists");
        return;
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for (theta, objective) in [
        (0.5, Objective::LeastSquares),
        (0.0, Objective::LeastSquares),
        (0.5, Objective::PoissonMle),
    ] {
        let model = EllipticalGaussian::new(theta).expect("valid θ");
        let opts = FitOptions {
            objective,
            ..FitOptions::default()
        };
        let mut f = Fitter::new(model, opts).expect("valid options");
        let size = 9;
        let grid = PixelGrid::new(size, size);
        let mut values = vec![0.0; grid.stride()];
        let mut jac = vec![0.0; grid.stride() * 6];
        for _ in 0..200 {
            let p = [
                rng.gen_range(3.5..5.5),
                rng.gen_range(3.5..5.5),
                rng.gen_range(1.0..1.8),
                rng.gen_range(1.0..1.8),
                rng.gen_range(50.0..400.0),
                rng.gen_range(1.0..10.0),
            ];
            model.evaluate_window(&p, &grid, &mut values, &mut jac);
            let w: Vec<f32> = values[..size * size]
                .iter()
                .map(|&mu| Poisson::new(mu).map_or(0.0, |d| d.sample(&mut rng)) as f32)
                .collect();
            let a = f.fit_impl(&w, size, size, None);
            let b = avx2.run(|| f.fit_impl(&w, size, size, None));
            assert_eq!(a.status, b.status);
            assert_eq!(a.iterations, b.iterations);
            for k in 0..6 {
                let tol = 1e-9 * (1.0 + a.params[k].abs());
                assert!(
                    (a.params[k] - b.params[k]).abs() <= tol,
                    "param {k}: {} vs {}",
                    a.params[k],
                    b.params[k]
                );
                let (ea, eb) = (a.std_errors[k], b.std_errors[k]);
                assert!(
                    ea == eb || (ea - eb).abs() <= 1e-9 * ea.abs(),
                    "error {k}: {ea} vs {eb}"
                );
            }
        }
    }
}
