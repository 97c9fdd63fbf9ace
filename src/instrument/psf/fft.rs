//! Square 2D FFTs of the PSF model that skip the rows known to be zero on input and the rows not needed on
//! output, with one transpose per transform.
//!
//! A 2D transform is row FFTs, a transpose and row FFTs again; its result is left transposed (`buf[x·n + y]`
//! for an input `buf[y·n + x]`). The pupil is non-zero only on the rows of its disc and the PSF spectrum is
//! needed only inside its band, so the first pass runs on those rows alone and the transpose fills the rest
//! with zeros; or the second pass runs only on the rows the caller reads.

use std::ops::Range;
use std::sync::Arc;

use rustfft::num_complex::Complex64;
use rustfft::Fft;

/// The indices `m mod n` with `|m| ≤ h`: `0..h+1` and `n−h..n` (the whole `0..n` and an empty range once
/// they overlap).
pub(crate) fn wrapped(h: usize, n: usize) -> [Range<usize>; 2] {
    if 2 * h + 1 >= n {
        [0..n, n..n]
    } else {
        [0..h + 1, n - h..n]
    }
}

/// Transform `src` (`n × n`, row-major) into `dst`, transposed: row FFTs of the rows in `rows` of `src`
/// (the others are taken as zero and never read), transpose, then row FFTs of the rows in `out_rows` of
/// `dst` (the other rows of `dst` are left unspecified). `src` is overwritten.
pub(crate) fn fft2_t(
    src: &mut [Complex64],
    dst: &mut [Complex64],
    n: usize,
    fft: &Arc<dyn Fft<f64>>,
    rows: &[Range<usize>; 2],
    out_rows: &[Range<usize>; 2],
    scratch: &mut [Complex64],
) {
    let scratch = &mut scratch[..fft.get_inplace_scratch_len()];
    for r in rows.iter().filter(|r| !r.is_empty()) {
        fft.process_with_scratch(&mut src[r.start * n..r.end * n], scratch);
    }
    // Columns `rows` of dst come from src; the rest of each dst row is zero.
    let zero = rows[0].end..rows[1].start;
    if !zero.is_empty() {
        for row in dst.chunks_exact_mut(n) {
            row[zero.clone()].fill(Complex64::default());
        }
    }
    for r in rows.iter().filter(|r| !r.is_empty()) {
        transpose_block(src, dst, n, r.clone(), 0..n);
    }
    for r in out_rows.iter().filter(|r| !r.is_empty()) {
        fft.process_with_scratch(&mut dst[r.start * n..r.end * n], scratch);
    }
}

/// Transform `src` (`n × n`, row-major, every row used) into `dst`, transposed, when only the rows
/// `out_rows` of the result are needed: row FFTs of `src`, transpose of its columns `out_rows` only, row FFTs
/// of those rows of `dst`. `src` is overwritten; the other rows of `dst` are left unspecified.
pub(crate) fn fft2_t_out(
    src: &mut [Complex64],
    dst: &mut [Complex64],
    n: usize,
    fft: &Arc<dyn Fft<f64>>,
    out_rows: &[Range<usize>; 2],
    scratch: &mut [Complex64],
) {
    let scratch = &mut scratch[..fft.get_inplace_scratch_len()];
    fft.process_with_scratch(&mut src[..n * n], scratch);
    for r in out_rows.iter().filter(|r| !r.is_empty()) {
        transpose_block(src, dst, n, 0..n, r.clone());
        fft.process_with_scratch(&mut dst[r.start * n..r.end * n], scratch);
    }
}

/// `dst[j·n + i] = src[i·n + j]` for `i` in `rows`, `j` in `cols`, in cache-sized blocks.
fn transpose_block(
    src: &[Complex64],
    dst: &mut [Complex64],
    n: usize,
    rows: Range<usize>,
    cols: Range<usize>,
) {
    const B: usize = 16;
    let mut bi = rows.start;
    while bi < rows.end {
        let ie = (bi + B).min(rows.end);
        let mut bj = cols.start;
        while bj < cols.end {
            let je = (bj + B).min(cols.end);
            for i in bi..ie {
                let srow = &src[i * n + bj..i * n + je];
                for (j, v) in (bj..je).zip(srow) {
                    dst[j * n + i] = *v;
                }
            }
            bj = je;
        }
        bi = ie;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rustfft::FftPlanner;

    /// Direct 2D DFT (sign −1), the result transposed as the pruned transforms leave it.
    fn dft2_t(a: &[Complex64], n: usize) -> Vec<Complex64> {
        let w = |k: usize| {
            Complex64::from_polar(1.0, -2.0 * std::f64::consts::PI * k as f64 / n as f64)
        };
        let mut out = vec![Complex64::default(); n * n];
        for ky in 0..n {
            for kx in 0..n {
                let mut s = Complex64::default();
                for y in 0..n {
                    for x in 0..n {
                        s += a[y * n + x] * w((kx * x + ky * y) % n);
                    }
                }
                out[kx * n + ky] = s;
            }
        }
        out
    }

    #[test]
    fn pruned_transforms_equal_the_direct_dft_on_the_rows_they_promise() {
        let n = 12;
        let fft = FftPlanner::new().plan_fft_forward(n);
        let mut scratch = vec![Complex64::default(); fft.get_inplace_scratch_len()];
        let h = 2;
        let rows = wrapped(h, n);
        assert_eq!(rows, [0..3, 10..12]);
        assert_eq!(wrapped(6, n), [0..12, 12..12]);
        // Input non-zero only on the rows |m| ≤ 2; garbage elsewhere must not be read.
        let mut a = vec![Complex64::default(); n * n];
        for y in 0..n {
            for x in 0..n {
                let v = Complex64::new((x * 7 + y * 3) as f64 % 5.0 - 2.0, (x * y) as f64 % 3.0);
                a[y * n + x] = if rows.iter().any(|r| r.contains(&y)) {
                    v
                } else {
                    Complex64::default()
                };
            }
        }
        let want = dft2_t(&a, n);
        let mut src = a.clone();
        for y in 3..10 {
            src[y * n..(y + 1) * n].fill(Complex64::new(1e9, -1e9));
        }
        let mut dst = vec![Complex64::new(7.0, 7.0); n * n];
        fft2_t(
            &mut src,
            &mut dst,
            n,
            &fft,
            &rows,
            &wrapped(n, n),
            &mut scratch,
        );
        for (g, w) in dst.iter().zip(&want) {
            assert!((g - w).norm() < 1e-9, "{g} vs {w}");
        }
        // Dense input, only the rows |m| ≤ 2 of the result.
        let mut src = a.clone();
        for (k, v) in src.iter_mut().enumerate() {
            *v += Complex64::new((k % 4) as f64, 0.5);
        }
        let dense = src.clone();
        let want = dft2_t(&dense, n);
        let mut dst = vec![Complex64::default(); n * n];
        fft2_t_out(&mut src, &mut dst, n, &fft, &rows, &mut scratch);
        for r in &rows {
            for k in r.start * n..r.end * n {
                assert!((dst[k] - want[k]).norm() < 1e-9, "{k}");
            }
        }
    }
}
