//! Branch-free, inlinable `exp` and `ln` for the per-pixel kernels.
//!
//! `f64::exp` / `f64::ln` are calls into the C library, which stops the compiler from vectorising the
//! per-pixel loops; the Gaussian exponent (and, for MLE, the log-likelihood) is then the most expensive
//! part of a fit iteration. The versions here are plain arithmetic, so loops over pixels vectorise:
//! * [`exp`]: Cody–Waite range reduction `x = k·ln2 + r`, `|r| ≤ ln2/2`, a degree-12 Taylor polynomial in
//!   Estrin form, and `2^k` built from the exponent bits. Relative error < 1e-15 on `[−708, 709]`;
//!   arguments below −708 return `e^−708 ≈ 3e−308` instead of a subnormal (fast, and far below any
//!   photon count).
//! * [`ln`]: `x = 2^e·m` with `m ∈ [√½, √2)`, `ln m = 2·atanh(s)`, `s = (m − 1)/(m + 1)`, odd series to
//!   `s¹⁹`. Error < 1e-15 (relative, or absolute near `x = 1`) for positive normal `x`; callers must
//!   ensure `x > 0` and normal.
//!
//! * [`ln_f32`]: single precision for the likelihood terms of the joint MLE (its 8-lane AVX2 twin is
//!   `util::simd`'s `ln8`): `x = 2^e·m`, `m ∈ [√½, √2)`, `ln m` by the degree-9 polynomial in `m − 1` of Cephes'
//!   `logf` (no division). Error ≤ 2 ulp of the result, or 1e-7 absolute near `x = 1`.
//!
//! All are checked against the C library in the tests.

/// `log2(e)`.
const LOG2E: f64 = std::f64::consts::LOG2_E;
/// High part of `ln 2` (trailing mantissa bits zero, so `k·LN2_HI` is exact for `|k| < 2^20`).
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
/// Low part of `ln 2`.
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
/// `1.5·2^52`: adding it rounds to the nearest integer and leaves that integer in the low mantissa bits.
const SHIFT: f64 = 6_755_399_441_055_744.0;

/// `e^x`, relative error < 1e-15 for `x ∈ [−708, 709]`; clamps the argument to that range.
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    let x = x.clamp(-708.0, 709.0);
    let t = x * LOG2E + SHIFT;
    let k = t - SHIFT;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    // Taylor coefficients 1/j!, j = 0..12; |r| ≤ 0.3466 so the truncation error is < 2e-16.
    const C2: f64 = 1.0 / 2.0;
    const C3: f64 = 1.0 / 6.0;
    const C4: f64 = 1.0 / 24.0;
    const C5: f64 = 1.0 / 120.0;
    const C6: f64 = 1.0 / 720.0;
    const C7: f64 = 1.0 / 5040.0;
    const C8: f64 = 1.0 / 40320.0;
    const C9: f64 = 1.0 / 362_880.0;
    const C10: f64 = 1.0 / 3_628_800.0;
    const C11: f64 = 1.0 / 39_916_800.0;
    const C12: f64 = 1.0 / 479_001_600.0;
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let p01 = 1.0 + r;
    let p23 = C2 + C3 * r;
    let p45 = C4 + C5 * r;
    let p67 = C6 + C7 * r;
    let p89 = C8 + C9 * r;
    let p1011 = C10 + C11 * r;
    let lo = p01 + r2 * p23 + r4 * (p45 + r2 * p67);
    let hi = p89 + r2 * p1011 + r4 * C12;
    let p = lo + r8 * hi;
    // k is in the low bits of t's mantissa: bits(t) − bits(SHIFT) = k (two's complement).
    let ki = (t.to_bits() as i64).wrapping_sub(SHIFT.to_bits() as i64);
    let scale = f64::from_bits(((ki + 1023) as u64) << 52);
    p * scale
}

/// `ln x` for positive, normal, finite `x` (error < 1e-15); other inputs give meaningless finite values.
#[inline(always)]
pub(crate) fn ln(x: f64) -> f64 {
    const MANTISSA: u64 = 0x000F_FFFF_FFFF_FFFF;
    const ONE_BITS: u64 = 0x3FF0_0000_0000_0000;
    const TWO52: f64 = 4_503_599_627_370_496.0;
    let bits = x.to_bits();
    // Biased exponent as f64 without an int→float conversion: 2^52 + e_biased, minus 2^52.
    let e_biased = f64::from_bits(0x4330_0000_0000_0000 | (bits >> 52)) - TWO52;
    let m = f64::from_bits((bits & MANTISSA) | ONE_BITS);
    let big = m > std::f64::consts::SQRT_2;
    let m = if big { m * 0.5 } else { m };
    let e = e_biased - if big { 1022.0 } else { 1023.0 };
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let s4 = s2 * s2;
    let s8 = s4 * s4;
    // 1 + s²/3 + s⁴/5 + … + s¹⁸/19 in Estrin form.
    let p01 = 1.0 + s2 * (1.0 / 3.0);
    let p23 = 1.0 / 5.0 + s2 * (1.0 / 7.0);
    let p45 = 1.0 / 9.0 + s2 * (1.0 / 11.0);
    let p67 = 1.0 / 13.0 + s2 * (1.0 / 15.0);
    let p89 = 1.0 / 17.0 + s2 * (1.0 / 19.0);
    let p = (p01 + s4 * p23) + s8 * ((p45 + s4 * p67) + s8 * p89);
    let lnm = 2.0 * s * p;
    e * LN2_HI + (lnm + e * LN2_LO)
}

/// Coefficients of Cephes' `logf` polynomial: `ln(1 + f) ≈ f − f²/2 + f³·P(f)`, highest first.
pub(crate) const LNF_P: [f32; 9] = [
    7.037_683_6e-2,
    -1.151_461e-1,
    1.167_699_9e-1,
    -1.242_014_1e-1,
    1.424_932_3e-1,
    -1.666_805_8e-1,
    2.000_071_4e-1,
    -2.499_999_4e-1,
    3.333_333e-1,
];
/// `ln 2` split for `e·ln 2` (Cephes): the high part has trailing zero bits.
pub(crate) const LNF_HI: f32 = 0.693_359_4;
/// Low part of `ln 2` (`ln 2 − LNF_HI`).
pub(crate) const LNF_LO: f32 = -2.121_944_4e-4;

/// `ln x` in single precision for positive, normal, finite `x` (error ≤ 2 ulp, or 1e-7 absolute near 1);
/// other inputs give meaningless finite values. `util::simd`'s `ln8` does the same operations lane for lane,
/// so the two agree bit for bit.
#[inline(always)]
pub(crate) fn ln_f32(x: f32) -> f32 {
    let bits = x.to_bits() as i32;
    // x = 2^(e + 1)·m with m ∈ [0.5, 1).
    let e = ((bits >> 23) & 0xff) - 126;
    let m = f32::from_bits(((bits & 0x007f_ffff) | 0x3f00_0000) as u32);
    let small = m < std::f32::consts::FRAC_1_SQRT_2;
    let e = e as f32 - if small { 1.0 } else { 0.0 };
    let f = if small { m + m } else { m } - 1.0;
    let z = f * f;
    let mut y = LNF_P[0];
    for &c in &LNF_P[1..] {
        y = y * f + c;
    }
    let y = y * f * z + e * LNF_LO - 0.5 * z;
    (f + y) + e * LNF_HI
}

/// `ln Γ(x)` for `x ≥ 1` (relative error < 1e-13, absolute < 1e-14 near the zeros at 1 and 2): shifted up
/// by the recurrence `Γ(x) = Γ(x + k)/(x(x + 1)…(x + k − 1))` to `x + k ≥ 12`, then Stirling's series to
/// `x⁻⁹`; branch-free apart from the shift count, and no libm call (libm's `lgamma` of every pixel's
/// fractional count was 15 % of a spline-MLE run with read noise).
#[inline(always)]
pub(crate) fn ln_gamma(x: f64) -> f64 {
    // Shift: product of x … x + k − 1 (k ≤ 11 for x ≥ 1), one ln at the end.
    let mut prod = 1.0;
    let mut y = x;
    while y < 12.0 {
        prod *= y;
        y += 1.0;
    }
    const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;
    let r = 1.0 / y;
    let r2 = r * r;
    // 1/(12y) − 1/(360y³) + 1/(1260y⁵) − 1/(1680y⁷) + 1/(1188y⁹).
    let series = r
        * (1.0 / 12.0
            + r2 * (-1.0 / 360.0
                + r2 * (1.0 / 1260.0 + r2 * (-1.0 / 1680.0 + r2 * (1.0 / 1188.0)))));
    (y - 0.5) * ln(y) - y + HALF_LN_2PI + series - ln(prod)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn ln_gamma_matches_libm() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut worst: f64 = 0.0;
        for i in 0..100_000 {
            let x: f64 = match i % 3 {
                0 => rng.gen_range(1.0..3.0),
                1 => rng.gen_range(1.0..50.0),
                _ => rng.gen_range(1.0..1e6),
            };
            let want = libm::lgamma(x);
            let got = ln_gamma(x);
            worst = worst.max((got - want).abs() / want.abs().max(1.0));
        }
        for k in 1..200 {
            let x = k as f64;
            let want = libm::lgamma(x);
            worst = worst.max((ln_gamma(x) - want).abs() / want.abs().max(1.0));
        }
        assert!(worst < 1e-13, "worst relative error {worst:e}");
    }

    #[test]
    fn exp_matches_std_exp() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            // Dense near 0 (where the model lives) plus the whole valid range.
            let x: f64 = if i % 2 == 0 {
                rng.gen_range(-50.0..5.0)
            } else {
                rng.gen_range(-708.0..709.0)
            };
            let want = x.exp();
            let got = exp(x);
            worst = worst.max(((got - want) / want).abs());
        }
        for x in [
            0.0,
            -0.5 * std::f64::consts::LN_2,
            0.5 * std::f64::consts::LN_2,
            -708.0,
            709.0,
        ] {
            let want = f64::exp(x);
            worst = worst.max(((exp(x) - want) / want).abs());
        }
        assert!(worst < 1e-15, "worst relative error {worst:e}");
        assert_eq!(exp(0.0), 1.0);
        // Clamping: very negative arguments give a tiny normal number, never a subnormal or NaN.
        let tiny = exp(-1.0e6);
        assert!(tiny > 0.0 && tiny.is_normal() && tiny < 1e-300);
        assert!(exp(f64::NAN).is_nan());
    }

    #[test]
    fn ln_matches_std_ln() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut worst: f64 = 0.0;
        let mut check = |x: f64| {
            let want = x.ln();
            let err = (ln(x) - want).abs() / want.abs().max(1.0);
            worst = worst.max(err);
        };
        for i in 0..200_000 {
            match i % 3 {
                0 => check(rng.gen_range(1e-3..1e4)),
                1 => check(rng.gen_range(0.5..2.0)),
                _ => check(10f64.powf(rng.gen_range(-300.0..300.0))),
            }
        }
        for x in [
            1.0,
            std::f64::consts::SQRT_2,
            0.5,
            2.0,
            f64::MIN_POSITIVE,
            f64::MAX,
            1.0 + 1e-15,
        ] {
            check(x);
        }
        assert!(worst < 1e-15, "worst error {worst:e}");
        assert_eq!(ln(1.0), 0.0);
        // Near 1 the relative error must stay small too (s is computed without cancellation).
        let x = 1.0 + 1e-10;
        assert!(((ln(x) - x.ln()) / x.ln()).abs() < 1e-14);
    }

    #[test]
    fn ln_f32_matches_std_ln() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut xs: Vec<f32> = (0..200_000)
            .map(|i| match i % 3 {
                0 => rng.gen_range(1e-3f32..1e4),
                1 => rng.gen_range(0.5f32..2.0),
                _ => 10f32.powf(rng.gen_range(-37.0..38.0)),
            })
            .collect();
        xs.extend([
            1.0,
            std::f32::consts::FRAC_1_SQRT_2,
            std::f32::consts::SQRT_2,
            0.5,
            2.0,
            f32::MIN_POSITIVE,
            f32::MAX,
            1.0 + f32::EPSILON,
            1.0 - f32::EPSILON / 2.0,
        ]);
        let mut worst: f64 = 0.0;
        for &x in &xs {
            let want = f64::from(x).ln();
            let got = f64::from(ln_f32(x));
            // ≤ 2 ulp of the result (an ulp of ln x is 2^−23·|ln x| at most), or 1e-7 absolute near 1.
            let err = (got - want).abs() / (want.abs() * 2.4e-7).max(1e-7);
            worst = worst.max(err);
        }
        assert!(worst <= 1.0, "worst error {worst} of the allowance");
        assert_eq!(ln_f32(1.0), 0.0);
        // Near 1: relative accuracy (f = m − 1 is exact).
        let x = 1.0f32 + 64.0 * f32::EPSILON;
        let want = f64::from(x).ln();
        assert!(((f64::from(ln_f32(x)) - want) / want).abs() < 3e-7);
    }
}
