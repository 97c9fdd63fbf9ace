//! Instruction-set dispatch for the fitter's hot loop.
//!
//! The default build targets baseline x86-64 (SSE2), which processes two `f64` (four `f32`) lanes per
//! instruction. On CPUs with AVX2 and FMA, [`Fitter::fit`] runs the same code compiled for those features
//! (four `f64` / eight `f32` lanes): the model kernels, the `JᵀJ` dot products, the standard errors and the
//! small linear solves are inlined into [`fit_avx2`], so the compiler vectorises them for AVX2. Results
//! are identical (no fused multiply–add is introduced: Rust does not contract `a·b + c`, and the lane
//! sums are written with explicit lanes). The feature test is cached by the standard library (one atomic
//! load).
//!
//! The joint spline MLE ([`JointFitter::fit`]) has the same two instances; its per-pixel gradient and
//! Fisher sums have, in addition, a hand-written AVX2 kernel (`mle::fisher_chunks_avx2`, bit-identical to
//! the portable lanes), because the compiler's vectorisation of them stayed 2-lane. The same pattern —
//! an AVX2 instance or hand-written kernel behind the runtime check — serves the joint detection's depth
//! scan and the sigma clipping's lane sums (`detect`), the deviance table (`mle`) and the spline's public
//! evaluation entry points (`spline`); with the spline's prefetch hints these are the crate's `unsafe`:
//! calling a `#[target_feature]` function is unsafe because running AVX2 instructions on a CPU without
//! them is undefined behaviour; each call is guarded by the runtime check (and the kernels' unaligned
//! loads/stores stay inside slices of checked length).

use super::gaussian::{FitModel, FitResult, Fitter};
use crate::localize::fit::spline_mle::{
    ChannelGeometry, JointFitter, JointWindows, MleFit, MleScratch,
};

pub(crate) use crate::util::simd::avx2_fma;

/// [`Fitter::fit`] compiled for AVX2 + FMA. Callers must have checked [`avx2_fma`].
#[inline]
pub(crate) fn fit_avx2<M: FitModel<N>, const N: usize>(
    f: &mut Fitter<M, N>,
    window: &[f32],
    width: usize,
    height: usize,
    init: Option<&[f64; N]>,
) -> FitResult<N> {
    debug_assert!(avx2_fma());
    #[allow(unsafe_code)]
    // SAFETY: only reached when `avx2_fma()` returned true (see `Fitter::fit`), so the CPU executes the
    // AVX2/FMA instructions of `fit_avx2_impl`.
    unsafe {
        fit_avx2_impl(f, window, width, height, init)
    }
}

/// The AVX2 + FMA instance of the fit body.
#[target_feature(enable = "avx2,fma")]
fn fit_avx2_impl<M: FitModel<N>, const N: usize>(
    f: &mut Fitter<M, N>,
    window: &[f32],
    width: usize,
    height: usize,
    init: Option<&[f64; N]>,
) -> FitResult<N> {
    f.fit_impl(window, width, height, init)
}

/// [`JointFitter::fit`] compiled for AVX2 + FMA (the spline evaluation, the Fisher sums and the deviance
/// are inlined into it). Callers must have checked [`avx2_fma`].
#[inline]
pub(crate) fn joint_fit_avx2<G: ChannelGeometry>(
    f: &JointFitter<G>,
    w: &JointWindows,
    start: (f64, f64, f64),
    s: &mut MleScratch,
) -> MleFit {
    debug_assert!(avx2_fma());
    #[allow(unsafe_code)]
    // SAFETY: only reached when `avx2_fma()` returned true (see `JointFitter::fit`), so the CPU executes
    // the AVX2/FMA instructions of `joint_fit_avx2_impl`.
    unsafe {
        joint_fit_avx2_impl(f, w, start, s)
    }
}

/// The AVX2 + FMA instance of the joint fit body.
#[target_feature(enable = "avx2,fma")]
fn joint_fit_avx2_impl<G: ChannelGeometry>(
    f: &JointFitter<G>,
    w: &JointWindows,
    start: (f64, f64, f64),
    s: &mut MleScratch,
) -> MleFit {
    f.fit_impl(w, start, s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::fit::gaussian::{
        EllipticalGaussian, FitModel, FitOptions, Objective, PixelGrid,
    };
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Poisson};

    /// The AVX2 instance returns the same fits as the portable one (positions, errors, status, iterations)
    /// on noisy windows, for least squares and Poisson MLE, general and separable kernels.
    #[test]
    fn avx2_path_matches_portable() {
        if !avx2_fma() {
            eprintln!("CPU without AVX2/FMA: only the portable path exists");
            return;
        }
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
                let b = fit_avx2(&mut f, &w, size, size, None);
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
}
