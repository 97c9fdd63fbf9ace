//! Small FFT helpers shared by the stages (PSF templates, scene synthesis, depth maps, the pipeline).

use rustfft::num_complex::Complex64;

/// In-place 2D FFT of a square `n × n` row-major buffer (unnormalised; direction given by the plan).
pub fn fft2_square(buf: &mut [Complex64], n: usize, fft: &dyn rustfft::Fft<f64>) {
    fft.process(buf);
    let mut t = vec![Complex64::default(); n * n];
    for r in 0..n {
        for c in 0..n {
            t[c * n + r] = buf[r * n + c];
        }
    }
    fft.process(&mut t);
    for r in 0..n {
        for c in 0..n {
            buf[c * n + r] = t[r * n + c];
        }
    }
}
