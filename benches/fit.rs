//! Fits per second of the Levenberg–Marquardt spot fitter (`ckm::localize::fit::gaussian`).
//!
//! Windows of 7×7, 9×9 and 11×11 px with one Poisson-noise elliptical Gaussian spot (σ = 1.3 px,
//! background 10 e⁻/px, photons scaled with the window: 1000 / 2000 / 3000, random sub-pixel position)
//! are generated once, outside the timed loop. Timed: one `Fitter::fit` per window from the model's own
//! initial guess (single thread), and `fit_batch` over all windows on all rayon threads. Cases: least
//! squares with θ = 0.5 rad (general kernel) and θ = 0 (separable kernel) with the default sandwich
//! errors, least squares with the cheaper homoscedastic errors, and Poisson MLE. The throughput
//! criterion prints is in fits (elements) per second.
//!
//! Run: `cargo bench --bench fit`.

// `criterion_group!` expands to an undocumented `pub fn`.
#![allow(missing_docs)]

use ckm::localize::fit::gaussian::{
    fit_batch, EllipticalGaussian, FitOptions, Fitter, LsErrorModel, Objective,
};
use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::time::Duration;

/// Number of pre-generated windows per size.
const COUNT: usize = 2000;

/// Mean iterations and converged fraction (printed once per case, outside the timing).
fn report(label: &str, model: EllipticalGaussian, opts: FitOptions, rois: &[f32], size: usize) {
    let mut f = Fitter::new(model, opts).expect("valid options");
    let (mut it, mut ok) = (0u64, 0usize);
    for w in rois.chunks_exact(size * size) {
        let r = f.fit(w, size, size, None);
        it += u64::from(r.iterations);
        ok += usize::from(r.is_converged());
    }
    eprintln!(
        "{label} {size}x{size}: mean iterations {:.2}, converged {:.1} %",
        it as f64 / COUNT as f64,
        100.0 * ok as f64 / COUNT as f64
    );
}

fn bench_fit(c: &mut Criterion) {
    let sandwich = LsErrorModel::Sandwich;
    let cases = [
        ("ls_theta0.5", 0.5, Objective::LeastSquares, sandwich),
        ("ls_theta0", 0.0, Objective::LeastSquares, sandwich),
        (
            "ls_homoscedastic_theta0.5",
            0.5,
            Objective::LeastSquares,
            LsErrorModel::Homoscedastic,
        ),
        ("mle_theta0.5", 0.5, Objective::PoissonMle, sandwich),
    ];
    for (label, theta, objective, ls_errors) in cases {
        let model = EllipticalGaussian::new(theta).expect("finite angle");
        let opts = FitOptions {
            objective,
            ls_errors,
            ..FitOptions::default()
        };
        let mut group = c.benchmark_group(format!("fit_{label}"));
        group
            .sample_size(20)
            .warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(2));
        for size in [7usize, 9, 11] {
            let (rois, _) = ckm::localize::fit::gaussian::benchmark_windows(
                &model,
                size,
                COUNT,
                42 + size as u64,
            );
            report(label, model, opts, &rois, size);
            group.throughput(Throughput::Elements(COUNT as u64));
            let mut fitter = Fitter::new(model, opts).expect("valid options");
            group.bench_with_input(BenchmarkId::new("single_thread", size), &rois, |b, rois| {
                b.iter(|| {
                    let mut acc = 0.0;
                    for w in rois.chunks_exact(size * size) {
                        acc += fitter.fit(black_box(w), size, size, None).params[0];
                    }
                    acc
                })
            });
            group.bench_with_input(BenchmarkId::new("all_threads", size), &rois, |b, rois| {
                b.iter(|| fit_batch(&model, &opts, black_box(rois), size, 0).map(|v| v.len()))
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench_fit);
criterion_main!(benches);
