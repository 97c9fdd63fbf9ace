//! Many square ROIs in parallel ([`fit_batch`], one [`Fitter`] per rayon worker) and the benchmark's
//! photon-noise windows ([`benchmark_windows`]).

use rayon::prelude::*;

use super::{EllipticalGaussian, FitError, FitModel, FitOptions, FitResult, FitScratch, Fitter};

/// Fit many square ROIs in parallel: `rois` holds `size × size` windows back to back (each row-major),
/// fitted from the model's initial guess with one [`Fitter`] per rayon worker. `threads = 0` uses the
/// global rayon pool, otherwise a pool of that many threads. Results are in ROI order.
///
/// # Errors
/// [`FitError::InvalidOptions`], [`FitError::RoiLength`] if `size` is 0 or `rois.len()` is not a
/// multiple of `size²`, [`FitError::ThreadPool`].
pub fn fit_batch<M, const N: usize>(
    model: &M,
    opts: &FitOptions,
    rois: &[f32],
    size: usize,
    threads: usize,
) -> Result<Vec<FitResult<N>>, FitError>
where
    M: FitModel<N> + Clone,
{
    batch(model, opts, rois, size, None, threads)
}

/// Like [`fit_batch`] but starting ROI `i` from `inits[i]` (parameters in the model's order, positions in
/// px within that ROI).
///
/// # Errors
/// As [`fit_batch`], plus [`FitError::InitCount`] if `inits.len()` differs from the number of ROIs.
pub fn fit_batch_with_init<M, const N: usize>(
    model: &M,
    opts: &FitOptions,
    rois: &[f32],
    size: usize,
    inits: &[[f64; N]],
    threads: usize,
) -> Result<Vec<FitResult<N>>, FitError>
where
    M: FitModel<N> + Clone,
{
    batch(model, opts, rois, size, Some(inits), threads)
}

/// Shared implementation of the batch entry points.
pub(super) fn batch<M, const N: usize>(
    model: &M,
    opts: &FitOptions,
    rois: &[f32],
    size: usize,
    inits: Option<&[[f64; N]]>,
    threads: usize,
) -> Result<Vec<FitResult<N>>, FitError>
where
    M: FitModel<N> + Clone,
{
    opts.validate()?;
    let n = size.checked_mul(size).unwrap_or(0);
    if n == 0 || !rois.len().is_multiple_of(n) {
        return Err(FitError::RoiLength {
            len: rois.len(),
            size,
        });
    }
    let count = rois.len() / n;
    if let Some(inits) = inits {
        if inits.len() != count {
            return Err(FitError::InitCount {
                inits: inits.len(),
                rois: count,
            });
        }
    }
    let opts = *opts;
    let make = || Fitter {
        model: model.clone(),
        opts,
        scratch: FitScratch::new(),
    };
    let run = || -> Vec<FitResult<N>> {
        rois.par_chunks_exact(n)
            .enumerate()
            .map_init(make, |f, (i, roi)| {
                f.fit(roi, size, size, inits.and_then(|v| v.get(i)))
            })
            .collect()
    };
    if threads == 0 {
        Ok(run())
    } else {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| FitError::ThreadPool(e.to_string()))?;
        Ok(pool.install(run))
    }
}

/// `count` Poisson-noise `size × size` windows of one elliptical Gaussian spot, for benchmarks
/// (`benches/fit.rs`, `ckm bench fit`): σ = 1.3 px, background 10 e⁻/px, 1000 / 2000 / 3000 photons for sides
/// ≤ 7, 8–9, ≥ 10 px, centre uniformly within ±0.5 px of the window centre. Returns the windows back to back
/// (row-major) and the true positions (px, centre of the first pixel at 0.5).
pub fn benchmark_windows(
    model: &EllipticalGaussian,
    size: usize,
    count: usize,
    seed: u64,
) -> (Vec<f32>, Vec<(f64, f64)>) {
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Poisson};
    let photons = match size {
        0..=7 => 1000.0,
        8..=9 => 2000.0,
        _ => 3000.0,
    };
    let (sx, sy) = (1.3, 1.3);
    let amp = photons / (2.0 * std::f64::consts::PI * sx * sy);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count * size * size);
    let mut truth = Vec::with_capacity(count);
    let mut grad = [0.0; 6];
    let c = size as f64 * 0.5;
    for _ in 0..count {
        let p = [
            c + rng.gen_range(-0.5..0.5),
            c + rng.gen_range(-0.5..0.5),
            sx,
            sy,
            amp,
            10.0,
        ];
        for i in 0..size * size {
            let (x, y) = ((i % size) as f64 + 0.5, (i / size) as f64 + 0.5);
            let mu = model.value_and_gradient(&p, x, y, &mut grad);
            let v = Poisson::new(mu).map_or(0.0, |d| d.sample(&mut rng));
            out.push(v as f32);
        }
        truth.push((p[0], p[1]));
    }
    (out, truth)
}
