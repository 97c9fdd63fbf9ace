//! The confidence of each pixel's depth (module docs, "Confidence"): the contrast of its cost curve in units
//! of the cost's noise, times a texture factor from the local contrast of the composed intensity — a
//! featureless region's cost curve is not flat at high SNR (the surrounding texture rings through the wide
//! PSF into the recoveries), so the curve alone would give a confident wrong depth there.

use ndarray::Array2;

use crate::depthmap::kernels::blur;
use crate::depthmap::minimum::Px;

/// Scale `Z₀` of the curve-contrast z-score in the confidence `1 − exp(−(Z/Z₀)²)` (module docs).
pub const CONFIDENCE_Z0: f64 = 6.0;
/// RMS contrast (relative to the local mean) of the recovered intensity above its noise at which the
/// texture confidence `1 − exp(−(C²/C_t²)²)` is `1 − 1/e` (module docs).
pub const TEXTURE_CONTRAST: f64 = 0.15;

/// Curve-contrast confidence `1 − exp(−(Z/Z₀)²)` of a pixel's streaming minimum `p` over `nd` depths, with
/// `Z = (mean − min) / min · zscale` (`zscale = √(N/2)`, N the aggregation support in px); 0 without a cost.
pub(super) fn curve_confidence(p: &Px, nd: usize, zscale: f64) -> f32 {
    let mean = f64::from(p.sum) / nd as f64;
    let best = f64::from(p.best);
    let z = if best > 0.0 {
        (mean - best) / best * zscale
    } else if mean > 0.0 {
        f64::INFINITY
    } else {
        0.0
    };
    let q = (z / CONFIDENCE_Z0).max(0.0);
    let conf = (1.0 - (-q * q).exp()) as f32;
    if p.best >= f32::MAX {
        0.0
    } else {
        conf
    }
}

/// Texture factor `1 − exp(−(C²/C_t²)²)` of a local squared contrast `C²` (module docs).
fn texture_factor(c2: f64) -> f64 {
    let q = c2 / (TEXTURE_CONTRAST * TEXTURE_CONTRAST);
    1.0 - (-q * q).exp()
}

/// Multiply `conf` by the texture factor of the composed intensity `inten` and return the intensity's local
/// variance (photons², Gaussian window `kern`): `C² = (var − g) / mean²`, with `g = passed_noise(i)` the noise
/// variance the filter chosen at pixel `i` (row-major index) passes.
pub(super) fn apply_texture(
    inten: &Array2<f32>,
    kern: &[f32],
    passed_noise: impl Fn(usize) -> f64,
    conf: &mut Array2<f32>,
) -> Array2<f32> {
    let (h, w) = inten.dim();
    let iv: Vec<f32> = inten
        .iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect();
    let i2: Vec<f32> = iv.iter().map(|v| v * v).collect();
    let ones = vec![1.0f32; h * w];
    let (mut m1, mut m2, mut nn, mut tmp) = (
        vec![0.0; h * w],
        vec![0.0; h * w],
        vec![0.0; h * w],
        vec![0.0; h * w],
    );
    blur(&iv, &mut m1, &mut tmp, h, w, kern);
    blur(&i2, &mut m2, &mut tmp, h, w, kern);
    blur(&ones, &mut nn, &mut tmp, h, w, kern);
    Array2::from_shape_fn((h, w), |(r, c)| {
        let i = r * w + c;
        let (a, b) = (m1[i] / nn[i], m2[i] / nn[i]);
        let var = f64::from((b - a * a).max(0.0));
        let g = passed_noise(i);
        let mean = f64::from(a);
        let c2 = if mean > 0.0 {
            (var - g).max(0.0) / (mean * mean)
        } else {
            0.0
        };
        conf[[r, c]] *= texture_factor(c2) as f32;
        var as f32
    })
}
