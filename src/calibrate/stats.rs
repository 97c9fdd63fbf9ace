//! Small statistics the calibration steps share: medians, least-squares slopes, nearest planes and
//! orientations modulo π.

use std::f64::consts::PI;

/// Index of the depth in `z` nearest to `v` (the first of equally near ones).
pub(super) fn nearest_index(z: &[f64], v: f64) -> usize {
    let mut best = 0;
    for (k, &zz) in z.iter().enumerate() {
        if (zz - v).abs() < (z[best] - v).abs() {
            best = k;
        }
    }
    best
}

/// Median of `v` (mean of the two middle values for an even count; NaN if empty).
pub(super) fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s: Vec<f64> = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// θ folded into (−π/2, π/2].
pub(super) fn wrap_theta(t: f64) -> f64 {
    let mut t = t % PI;
    if t <= -PI / 2.0 {
        t += PI;
    } else if t > PI / 2.0 {
        t -= PI;
    }
    t
}

/// Median of orientations modulo π (via doubled angles).
pub(super) fn circular_median_pi(v: &[f64]) -> f64 {
    let (s, c) = v.iter().fold((0.0, 0.0), |(s, c), t| {
        (s + (2.0 * t).sin(), c + (2.0 * t).cos())
    });
    let mean = 0.5 * s.atan2(c);
    // Median of deviations around the circular mean.
    let dev: Vec<f64> = v.iter().map(|t| wrap_theta(t - mean)).collect();
    wrap_theta(mean + median(&dev))
}

/// Slope of a least-squares line through (x, y) pairs (NaN for fewer than two).
pub(super) fn slope(p: &[(f64, f64)]) -> f64 {
    let n = p.len() as f64;
    if n < 2.0 {
        return f64::NAN;
    }
    let (mx, my) = (
        p.iter().map(|v| v.0).sum::<f64>() / n,
        p.iter().map(|v| v.1).sum::<f64>() / n,
    );
    let sxx: f64 = p.iter().map(|v| (v.0 - mx).powi(2)).sum();
    let sxy: f64 = p.iter().map(|v| (v.0 - mx) * (v.1 - my)).sum();
    sxy / sxx
}
