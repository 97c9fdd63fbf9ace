//! The one-sample Kolmogorov–Smirnov test against N(0, 1) that checks the normality of repeat-acquisition
//! differences: the statistic D = sup |F_n − Φ| and its p-value from the asymptotic Kolmogorov distribution
//! with Stephens' small-sample correction, p = Q((√n + 0.12 + 0.11/√n)·D).

use serde::{Deserialize, Serialize};

/// Standard normal CDF Φ(x) = ½(1 + erf(x/√2)).
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * (1.0 + libm::erf(x / std::f64::consts::SQRT_2))
}

/// Survival function of the Kolmogorov distribution, Q(λ) = P(K > λ) = 2 Σₖ (−1)^(k−1) e^(−2k²λ²); for
/// λ < 1.18 the equivalent series 1 − (√(2π)/λ) Σₖ e^(−(2k−1)²π²/(8λ²)) is used (both converge fast there).
/// Q(λ ≤ 0) = 1; NaN gives NaN.
pub fn kolmogorov_sf(lambda: f64) -> f64 {
    if lambda.is_nan() {
        return f64::NAN;
    }
    if lambda <= 0.0 {
        return 1.0;
    }
    let q = if lambda < 1.18 {
        let c = -std::f64::consts::PI.powi(2) / (8.0 * lambda * lambda);
        let sum: f64 = (1..=6)
            .map(|k| (c * f64::from(2 * k - 1).powi(2)).exp())
            .sum();
        1.0 - (2.0 * std::f64::consts::PI).sqrt() / lambda * sum
    } else {
        let sum: f64 = (1..=20)
            .map(|k| {
                let k = f64::from(k);
                let sign = if k % 2.0 == 1.0 { 1.0 } else { -1.0 };
                sign * (-2.0 * k * k * lambda * lambda).exp()
            })
            .sum();
        2.0 * sum
    };
    q.clamp(0.0, 1.0)
}

/// A one-sample Kolmogorov–Smirnov test result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KsTest {
    /// D = sup |F_n − Φ|.
    pub statistic: f64,
    /// Asymptotic p-value with Stephens' correction, Q((√n + 0.12 + 0.11/√n)·D).
    pub p_value: f64,
    /// Sample size.
    pub n: usize,
}

impl KsTest {
    /// NaN statistic and p-value, n = 0 (for samples the test cannot be run on).
    pub(super) const UNDEFINED: KsTest = KsTest {
        statistic: f64::NAN,
        p_value: f64::NAN,
        n: 0,
    };
}

/// One-sample KS test of `sample` against N(0, 1); sorts `sample` in place. Empty or non-finite samples
/// give NaN statistic and p-value.
pub fn ks_test_normal(sample: &mut [f64]) -> KsTest {
    let n = sample.len();
    if n == 0 || sample.iter().any(|x| !x.is_finite()) {
        return KsTest {
            n,
            ..KsTest::UNDEFINED
        };
    }
    sample.sort_unstable_by(f64::total_cmp);
    let nf = n as f64;
    let d = sample
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let f = normal_cdf(x);
            ((i + 1) as f64 / nf - f).max(f - i as f64 / nf)
        })
        .fold(0.0f64, f64::max);
    let sn = nf.sqrt();
    KsTest {
        statistic: d,
        p_value: kolmogorov_sf((sn + 0.12 + 0.11 / sn) * d),
        n,
    }
}
