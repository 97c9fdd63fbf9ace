//! The Poisson Fisher information of any [`FitModel`] on a window, with camera read noise, and the
//! Cramér–Rao bound it implies.

use super::{linalg, FitError, FitModel};

/// Poisson Fisher information `I = Σᵢ ∂μᵢ ∂μᵢᵀ / (μᵢ + read_var_e2)` of `model` at `params` over a
/// `width × height` window (e⁻ units; `read_var_e2` is an added Gaussian variance per pixel in e⁻², e.g.
/// `(read_noise_e)²`, or `var_adu/gain²` for sCMOS, the usual shifted-Poisson approximation).
///
/// # Errors
/// [`FitError::EmptyWindow`]; [`FitError::NonPositiveMean`] if `μ + read_var_e2` is not strictly positive
/// and finite at some pixel (or `read_var_e2` is negative / non-finite).
pub fn fisher_poisson<M: FitModel<N>, const N: usize>(
    model: &M,
    params: &[f64; N],
    width: usize,
    height: usize,
    read_var_e2: f64,
) -> Result<[[f64; N]; N], FitError> {
    if width == 0 || height == 0 {
        return Err(FitError::EmptyWindow { width, height });
    }
    if !(read_var_e2.is_finite() && read_var_e2 >= 0.0) {
        return Err(FitError::NonPositiveMean {
            x: f64::NAN,
            y: f64::NAN,
            value: read_var_e2,
        });
    }
    let mut fisher = [[0.0; N]; N];
    let mut grad = [0.0; N];
    for r in 0..height {
        for c in 0..width {
            let (x, y) = (c as f64 + 0.5, r as f64 + 0.5);
            let var = model.value_and_gradient(params, x, y, &mut grad) + read_var_e2;
            if !(var > 0.0 && var.is_finite() && grad.iter().all(|g| g.is_finite())) {
                return Err(FitError::NonPositiveMean { x, y, value: var });
            }
            for k in 0..N {
                let gk = grad[k] / var;
                for l in k..N {
                    fisher[k][l] += gk * grad[l];
                }
            }
        }
    }
    for k in 0..N {
        for l in 0..k {
            fisher[k][l] = fisher[l][k];
        }
    }
    Ok(fisher)
}

/// Cramér–Rao lower bound: the standard deviation `√(I⁻¹)ₖₖ` of each parameter (parameter units) for a
/// Fisher matrix `I` (e.g. from [`fisher_poisson`]).
///
/// # Errors
/// [`FitError::Singular`] if `I` is not positive definite.
pub fn crlb<const N: usize>(fisher: &[[f64; N]; N]) -> Result<[f64; N], FitError> {
    let diag = linalg::inverse_diagonal(fisher).ok_or(FitError::Singular)?;
    Ok(diag.map(f64::sqrt))
}
