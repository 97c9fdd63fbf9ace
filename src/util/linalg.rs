//! Tiny fixed-size dense linear algebra on stack arrays: Cholesky factorisation, solve and the diagonal of
//! the inverse of a symmetric positive-definite `N × N` matrix (`N ≤ 8` in practice).
//!
//! A pivot counts as zero (matrix singular) when it is not finite or falls below `PIVOT_RTOL` times the
//! corresponding original diagonal element: that parameter is then (numerically) a linear combination of
//! the ones before it, so the fit cannot determine it.

// Small fixed-size matrices read most clearly with explicit indices.
#![allow(clippy::needless_range_loop)]

/// Relative pivot threshold below which the matrix is treated as singular.
const PIVOT_RTOL: f64 = 1e-13;

/// Lower-triangular Cholesky factor `L` with `A = L·Lᵀ`, or `None` if `A` is not (numerically) positive
/// definite. Only the lower triangle of `a` is read.
#[inline(always)]
pub(crate) fn cholesky<const N: usize>(a: &[[f64; N]; N]) -> Option<[[f64; N]; N]> {
    let mut l = [[0.0; N]; N];
    cholesky_damped(a, 0.0, &mut l).then_some(l)
}

/// Cholesky factor of `A + λ·diag(A)` (Marquardt damping) into `l`; false if that matrix is not
/// (numerically) positive definite. Only the lower triangle of `a` is read.
///
/// Column by column, each column scaled by the reciprocal of its pivot: one division per column instead
/// of one per entry (divisions are the long-latency part of a 6×6 factorisation).
#[inline(always)]
pub(crate) fn cholesky_damped<const N: usize>(
    a: &[[f64; N]; N],
    lambda: f64,
    l: &mut [[f64; N]; N],
) -> bool {
    for j in 0..N {
        let mut d = a[j][j] * (1.0 + lambda);
        for k in 0..j {
            d -= l[j][k] * l[j][k];
        }
        if !(d.is_finite() && d > PIVOT_RTOL * a[j][j].abs()) {
            return false;
        }
        let ljj = d.sqrt();
        l[j][j] = ljj;
        let r = 1.0 / ljj;
        for i in j + 1..N {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            l[i][j] = s * r;
        }
        for i in 0..j {
            l[i][j] = 0.0;
        }
    }
    true
}

/// Reciprocals of the diagonal of a Cholesky factor.
#[inline(always)]
fn recip_diag<const N: usize>(l: &[[f64; N]; N]) -> [f64; N] {
    let mut r = [0.0; N];
    for i in 0..N {
        r[i] = 1.0 / l[i][i];
    }
    r
}

/// Solve `L·Lᵀ·x = b` given `L` and the reciprocals `rd` of its diagonal.
#[inline(always)]
fn solve_recip<const N: usize>(l: &[[f64; N]; N], rd: &[f64; N], b: &[f64; N]) -> [f64; N] {
    let mut y = [0.0; N];
    for i in 0..N {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s * rd[i];
    }
    let mut x = [0.0; N];
    for i in (0..N).rev() {
        let mut s = y[i];
        for k in i + 1..N {
            s -= l[k][i] * x[k];
        }
        x[i] = s * rd[i];
    }
    x
}

/// Solve `L·Lᵀ·x = b` given the Cholesky factor `L`.
#[inline(always)]
pub(crate) fn cholesky_solve<const N: usize>(l: &[[f64; N]; N], b: &[f64; N]) -> [f64; N] {
    solve_recip(l, &recip_diag(l), b)
}

/// Diagonal of `A⁻¹` for a symmetric positive-definite `A`, or `None` if `A` is singular.
pub(crate) fn inverse_diagonal<const N: usize>(a: &[[f64; N]; N]) -> Option<[f64; N]> {
    let l = cholesky(a)?;
    // A⁻¹ = L⁻ᵀ·L⁻¹, so (A⁻¹)_jj = Σ_i (L⁻¹)_ij². Column j of L⁻¹ by forward substitution on e_j.
    let mut diag = [0.0; N];
    for (j, dj) in diag.iter_mut().enumerate() {
        let mut col = [0.0; N];
        for i in j..N {
            let mut s = if i == j { 1.0 } else { 0.0 };
            for k in j..i {
                s -= l[i][k] * col[k];
            }
            col[i] = s / l[i][i];
        }
        *dj = col[j..].iter().map(|c| c * c).sum();
    }
    Some(diag)
}

/// Full inverse of a symmetric positive-definite `A` (column by column from the Cholesky factor), or
/// `None` if `A` is singular.
#[inline(always)]
pub(crate) fn inverse<const N: usize>(a: &[[f64; N]; N]) -> Option<[[f64; N]; N]> {
    let l = cholesky(a)?;
    let rd = recip_diag(&l);
    let mut inv = [[0.0; N]; N];
    for j in 0..N {
        let mut e = [0.0; N];
        e[j] = 1.0;
        let col = solve_recip(&l, &rd, &e);
        for i in 0..N {
            inv[i][j] = col[i];
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_spd<const N: usize>(rng: &mut ChaCha8Rng) -> [[f64; N]; N] {
        let mut m = [[0.0; N]; N];
        for row in m.iter_mut() {
            for v in row.iter_mut() {
                *v = rng.gen_range(-1.0..1.0);
            }
        }
        let mut a = [[0.0; N]; N];
        for i in 0..N {
            for j in 0..N {
                a[i][j] =
                    (0..N).map(|k| m[i][k] * m[j][k]).sum::<f64>() + if i == j { 0.5 } else { 0.0 };
            }
        }
        a
    }

    #[test]
    fn solve_and_inverse_match_nalgebra() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let a = random_spd::<6>(&mut rng);
            let b: [f64; 6] = std::array::from_fn(|_| rng.gen_range(-2.0..2.0));
            let l = cholesky(&a).unwrap();
            let x = cholesky_solve(&l, &b);
            let mut ld = [[0.0; 6]; 6];
            assert!(cholesky_damped(&a, 0.0, &mut ld));
            assert_eq!(ld, l);
            // Damped: the factor of A + λ·diag(A).
            let mut ad = a;
            for (i, row) in ad.iter_mut().enumerate() {
                row[i] *= 1.5;
            }
            assert!(cholesky_damped(&a, 0.5, &mut ld));
            let lw = cholesky(&ad).unwrap();
            assert!(ld
                .iter()
                .flatten()
                .zip(lw.iter().flatten())
                .all(|(p, q)| (p - q).abs() < 1e-12));
            let na = nalgebra::SMatrix::<f64, 6, 6>::from_fn(|i, j| a[i][j]);
            let nb = nalgebra::SVector::<f64, 6>::from_fn(|i, _| b[i]);
            let nx = na.lu().solve(&nb).unwrap();
            let ninv = na.try_inverse().unwrap();
            let d = inverse_diagonal(&a).unwrap();
            let inv = inverse(&a).unwrap();
            for i in 0..6 {
                for j in 0..6 {
                    assert!((inv[i][j] - ninv[(i, j)]).abs() < 1e-9 * ninv[(i, i)].abs());
                }
                assert!((x[i] - nx[i]).abs() < 1e-9 * (1.0 + nx[i].abs()));
                assert!((d[i] - ninv[(i, i)]).abs() < 1e-9 * ninv[(i, i)].abs());
            }
        }
    }

    #[test]
    fn singular_matrices_are_rejected() {
        // Rank-deficient: third row/column = first + second.
        let a = [[2.0, 1.0, 3.0], [1.0, 2.0, 3.0], [3.0, 3.0, 6.0]];
        assert!(cholesky(&a).is_none());
        assert!(inverse_diagonal(&a).is_none());
        assert!(inverse(&a).is_none());
        let z = [[0.0; 2]; 2];
        assert!(cholesky(&z).is_none());
        let nan = [[f64::NAN, 0.0], [0.0, 1.0]];
        assert!(cholesky(&nan).is_none());
        let indefinite = [[1.0, 2.0], [2.0, 1.0]];
        assert!(cholesky(&indefinite).is_none());
    }
}
