//! Depth calibration tables: disparity → z (global and per field section) and the lateral-shift tables.
//!
//! * The signed disparity `d` (nm, along the calibrated disparity direction) of the calibration beads is averaged
//!   per z plane and fitted by a polynomial `d(z)` whose degree is chosen by cross-validation over held-out
//!   planes (the thesis used a quadratic, §4.4). The fit is inverted on a fine grid over the usable range where
//!   it is monotone: [`ZTable::z_of`].
//! * [`SectionTables`] hold one table per field section (thesis future work: field dependence), each falling
//!   back to the global table when it had too few beads; z estimates are interpolated bilinearly between
//!   section centres so that the map has no steps.
//! * [`LateralTable`] is a channel's bead translation versus z relative to its turning point (thesis `D_xy±`),
//!   one polynomial per axis.
//!
//! Polynomials are evaluated in a normalised variable `t = (z − centre)/scale` for conditioning.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// A polynomial in the normalised variable `t = (x − centre)/scale`: `Σ c_k t^k`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Poly {
    /// Coefficients, lowest order first.
    pub coeffs: Vec<f64>,
    /// Centre of the normalised variable.
    pub centre: f64,
    /// Scale of the normalised variable.
    pub scale: f64,
}

impl Poly {
    /// Value at `x`.
    pub fn eval(&self, x: f64) -> f64 {
        let t = (x - self.centre) / self.scale;
        self.coeffs.iter().rev().fold(0.0, |acc, c| acc * t + c)
    }

    /// Derivative d/dx at `x`.
    pub fn deriv(&self, x: f64) -> f64 {
        let t = (x - self.centre) / self.scale;
        let mut acc = 0.0;
        for (k, c) in self.coeffs.iter().enumerate().skip(1).rev() {
            acc = acc * t + k as f64 * c;
        }
        acc / self.scale
    }

    /// Degree.
    pub fn degree(&self) -> usize {
        self.coeffs.len().saturating_sub(1)
    }

    /// Weighted least-squares fit of degree `degree`; `None` if under-determined or non-finite.
    pub fn fit(x: &[f64], y: &[f64], w: Option<&[f64]>, degree: usize) -> Option<Poly> {
        let n = x.len();
        if n != y.len() || n < degree + 1 {
            return None;
        }
        let (lo, hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        if !(lo.is_finite() && hi.is_finite()) {
            return None;
        }
        let centre = 0.5 * (lo + hi);
        let scale = (0.5 * (hi - lo)).max(1e-12);
        let m = degree + 1;
        let mut a = DMatrix::zeros(n, m);
        let mut b = DVector::zeros(n);
        for i in 0..n {
            let wi = w.map_or(1.0, |w| w[i].max(0.0).sqrt());
            let t = (x[i] - centre) / scale;
            let mut p = 1.0;
            for k in 0..m {
                a[(i, k)] = wi * p;
                p *= t;
            }
            b[i] = wi * y[i];
        }
        let svd = a.svd(true, true);
        let sol = svd.solve(&b, 1e-12).ok()?;
        let coeffs: Vec<f64> = sol.iter().copied().collect();
        if coeffs.iter().any(|c| !c.is_finite()) {
            return None;
        }
        Some(Poly {
            coeffs,
            centre,
            scale,
        })
    }
}

/// A least-squares cubic B-spline on uniform knots over `[lo, hi]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BSpline {
    /// Start of the knot range.
    pub lo: f64,
    /// Knot spacing.
    pub h: f64,
    /// Number of knot intervals.
    pub intervals: usize,
    /// Coefficients (`intervals + 3`).
    pub coeffs: Vec<f64>,
}

impl BSpline {
    fn basis(&self, x: f64) -> (usize, [f64; 4], [f64; 4]) {
        let t = ((x - self.lo) / self.h).clamp(0.0, self.intervals as f64);
        let j = (t.floor() as usize).min(self.intervals - 1);
        let u = t - j as f64;
        let (u2, u3) = (u * u, u * u * u);
        let b = [
            (1.0 - u).powi(3) / 6.0,
            (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0,
            (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0,
            u3 / 6.0,
        ];
        let d = [
            -(1.0 - u).powi(2) / 2.0,
            (9.0 * u2 - 12.0 * u) / 6.0,
            (-9.0 * u2 + 6.0 * u + 3.0) / 6.0,
            u2 / 2.0,
        ];
        (j, b, d)
    }

    /// Value at `x` (clamped to the knot range).
    pub fn eval(&self, x: f64) -> f64 {
        let (j, b, _) = self.basis(x);
        (0..4).map(|k| self.coeffs[j + k] * b[k]).sum()
    }

    /// Derivative at `x`.
    pub fn deriv(&self, x: f64) -> f64 {
        let (j, _, d) = self.basis(x);
        (0..4).map(|k| self.coeffs[j + k] * d[k]).sum::<f64>() / self.h
    }

    /// Least-squares fit with knots about every `spacing` over the data range; `None` if under-determined.
    pub fn fit(x: &[f64], y: &[f64], spacing: f64) -> Option<BSpline> {
        let n = x.len();
        if n != y.len() || spacing.is_nan() || spacing <= 0.0 {
            return None;
        }
        let (lo, hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        if !(lo.is_finite() && hi > lo) {
            return None;
        }
        let intervals = (((hi - lo) / spacing).round() as usize).max(1);
        let m = intervals + 3;
        if n < m + 2 {
            return None;
        }
        let mut sp = BSpline {
            lo,
            h: (hi - lo) / intervals as f64,
            intervals,
            coeffs: vec![0.0; m],
        };
        let mut a = DMatrix::zeros(n, m);
        let b = DVector::from_column_slice(y);
        for i in 0..n {
            let (j, bb, _) = sp.basis(x[i]);
            for k in 0..4 {
                a[(i, j + k)] = bb[k];
            }
        }
        let sol = a.svd(true, true).solve(&b, 1e-12).ok()?;
        sp.coeffs = sol.iter().copied().collect();
        if sp.coeffs.iter().any(|c| !c.is_finite()) {
            return None;
        }
        Some(sp)
    }
}

/// A smooth 1D curve: polynomial or B-spline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Curve {
    /// Polynomial.
    Poly(Poly),
    /// Cubic B-spline.
    Spline(BSpline),
}

/// How a [`Curve`] is fitted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", content = "value", rename_all = "snake_case")]
pub enum CurveSpec {
    /// Polynomial of this degree.
    Poly(usize),
    /// Cubic B-spline with about this knot spacing (same unit as x).
    Spline(f64),
}

impl Curve {
    /// Value at `x`.
    pub fn eval(&self, x: f64) -> f64 {
        match self {
            Curve::Poly(p) => p.eval(x),
            Curve::Spline(s) => s.eval(x),
        }
    }

    /// Derivative at `x`.
    pub fn deriv(&self, x: f64) -> f64 {
        match self {
            Curve::Poly(p) => p.deriv(x),
            Curve::Spline(s) => s.deriv(x),
        }
    }

    /// Fit by `spec`.
    pub fn fit(x: &[f64], y: &[f64], spec: CurveSpec) -> Option<Curve> {
        match spec {
            CurveSpec::Poly(d) => Poly::fit(x, y, None, d).map(Curve::Poly),
            CurveSpec::Spline(h) => BSpline::fit(x, y, h).map(Curve::Spline),
        }
    }

    /// Add a constant.
    pub fn offset(&mut self, c: f64) {
        match self {
            Curve::Poly(p) => p.coeffs[0] += c,
            // B-spline bases sum to one: a constant shifts every coefficient.
            Curve::Spline(s) => s.coeffs.iter_mut().for_each(|v| *v += c),
        }
    }

    /// Short description, e.g. `poly(3)` or `spline(500)`.
    pub fn describe(&self) -> String {
        match self {
            Curve::Poly(p) => format!("polynomial, degree {}", p.degree()),
            Curve::Spline(s) => format!("cubic B-spline, knots every {:.0}", s.h),
        }
    }

    /// The spec that reproduces this curve's kind on other data.
    pub fn spec(&self) -> CurveSpec {
        match self {
            Curve::Poly(p) => CurveSpec::Poly(p.degree()),
            Curve::Spline(s) => CurveSpec::Spline(s.h),
        }
    }
}

/// Choose among curve specs by `folds`-fold interleaved cross-validation; returns (spec, CV rms). Simpler
/// candidates (earlier in the list) win unless a later one is better by more than 2 %.
pub fn select_curve(
    x: &[f64],
    y: &[f64],
    specs: &[CurveSpec],
    folds: usize,
) -> Option<(CurveSpec, f64)> {
    let n = x.len();
    let folds = folds.max(2).min(n.max(2));
    let mut best: Option<(CurveSpec, f64)> = None;
    for &spec in specs {
        let mut ss = 0.0;
        let mut cnt = 0usize;
        let mut ok = true;
        for f in 0..folds {
            let (mut xt, mut yt) = (Vec::new(), Vec::new());
            for i in 0..n {
                if i % folds != f {
                    xt.push(x[i]);
                    yt.push(y[i]);
                }
            }
            let Some(c) = Curve::fit(&xt, &yt, spec) else {
                ok = false;
                break;
            };
            for i in (f..n).step_by(folds) {
                let r = c.eval(x[i]) - y[i];
                ss += r * r;
                cnt += 1;
            }
        }
        if !ok || cnt == 0 {
            continue;
        }
        let rms = (ss / cnt as f64).sqrt();
        match best {
            Some((_, b)) if rms >= 0.98 * b => {}
            _ => best = Some((spec, rms)),
        }
    }
    best
}

/// Choose a polynomial degree in `degrees` by `folds`-fold cross-validation (interleaved folds over the sample
/// order); returns (degree, CV rms residual). `None` if no degree could be fitted.
pub fn select_degree(
    x: &[f64],
    y: &[f64],
    degrees: &[usize],
    folds: usize,
) -> Option<(usize, f64)> {
    let specs: Vec<CurveSpec> = degrees.iter().map(|&d| CurveSpec::Poly(d)).collect();
    match select_curve(x, y, &specs, folds)? {
        (CurveSpec::Poly(d), rms) => Some((d, rms)),
        _ => None,
    }
}

/// A monotone disparity → z table over a depth range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ZTable {
    /// Disparity as a function of depth, `d(z)` (nm → nm).
    pub curve: Curve,
    /// Usable depth range `[lo, hi]` (nm) where `d(z)` is monotone increasing.
    pub z_range_nm: (f64, f64),
    /// Fine depth grid (nm) over the range.
    pub grid_z_nm: Vec<f64>,
    /// `d(z)` on the grid (nm), strictly increasing.
    pub grid_d_nm: Vec<f64>,
    /// Cross-validated rms residual of the per-plane mean disparity (nm).
    pub cv_rms_nm: f64,
}

/// Result of a table lookup.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZLookup {
    /// Depth (nm).
    pub z_nm: f64,
    /// Local responsivity `d'(z)` (nm disparity per nm depth).
    pub slope: f64,
    /// True if the disparity was outside the table and the depth was clamped to the range end.
    pub clamped: bool,
}

impl ZTable {
    /// Build a table from `d(z)` restricted to `[lo, hi]`; `None` if `d` is not increasing there.
    pub fn new(curve: Curve, lo: f64, hi: f64, cv_rms_nm: f64) -> Option<ZTable> {
        if lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
            return None;
        }
        let n = 2001;
        let grid_z: Vec<f64> = (0..n)
            .map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64)
            .collect();
        let grid_d: Vec<f64> = grid_z.iter().map(|&z| curve.eval(z)).collect();
        if grid_d.windows(2).any(|w| w[1] <= w[0]) {
            return None;
        }
        Some(ZTable {
            curve,
            z_range_nm: (lo, hi),
            grid_z_nm: grid_z,
            grid_d_nm: grid_d,
            cv_rms_nm,
        })
    }

    /// Depth for disparity `d_nm` (linear interpolation on the fine grid, then one Newton step on the polynomial).
    pub fn z_of(&self, d_nm: f64) -> ZLookup {
        let g = &self.grid_d_nm;
        let zs = &self.grid_z_nm;
        let last = g.len() - 1;
        if !d_nm.is_finite() {
            return ZLookup {
                z_nm: f64::NAN,
                slope: f64::NAN,
                clamped: true,
            };
        }
        if d_nm <= g[0] || d_nm >= g[last] {
            let z = if d_nm <= g[0] { zs[0] } else { zs[last] };
            return ZLookup {
                z_nm: z,
                slope: self.curve.deriv(z),
                clamped: true,
            };
        }
        let i = g.partition_point(|&v| v < d_nm).clamp(1, last);
        let t = (d_nm - g[i - 1]) / (g[i] - g[i - 1]);
        let mut z = zs[i - 1] + t * (zs[i] - zs[i - 1]);
        let s = self.curve.deriv(z);
        if s > 0.0 {
            z -= (self.curve.eval(z) - d_nm) / s;
        }
        ZLookup {
            z_nm: z,
            slope: self.curve.deriv(z),
            clamped: false,
        }
    }
}

/// Fit a disparity table from per-plane mean disparities: curve chosen by cross-validation among `specs`, then
/// the largest interval around `z_centre` inside `[z_lo, z_hi]` where the fit is increasing with a slope of at
/// least `min_slope_frac` of its slope at `z_centre`.
pub fn fit_table(
    z: &[f64],
    d: &[f64],
    specs: &[CurveSpec],
    z_centre: f64,
    z_lo: f64,
    z_hi: f64,
    min_slope_frac: f64,
) -> Option<ZTable> {
    let (spec, cv) = select_curve(z, d, specs, 5)?;
    let curve = Curve::fit(z, d, spec)?;
    let s0 = curve.deriv(z_centre);
    if s0.is_nan() || s0 <= 0.0 {
        return None;
    }
    let step = ((z_hi - z_lo) / 2000.0).max(1e-3);
    let ok = |zz: f64| curve.deriv(zz) >= min_slope_frac * s0;
    let mut lo = z_centre.clamp(z_lo, z_hi);
    while lo - step >= z_lo && ok(lo - step) {
        lo -= step;
    }
    let mut hi = z_centre.clamp(z_lo, z_hi);
    while hi + step <= z_hi && ok(hi + step) {
        hi += step;
    }
    ZTable::new(curve, lo, hi, cv)
}

/// Default candidate curves for the disparity table: the thesis' quadratic, other low-order polynomials, and
/// cubic B-splines with knots every 4, 2, 1 and 0.5 µm.
pub fn default_table_specs() -> Vec<CurveSpec> {
    vec![
        CurveSpec::Poly(2),
        CurveSpec::Poly(1),
        CurveSpec::Poly(3),
        CurveSpec::Poly(5),
        CurveSpec::Spline(4000.0),
        CurveSpec::Spline(2000.0),
        CurveSpec::Spline(1000.0),
        CurveSpec::Spline(500.0),
    ]
}

/// Per-section disparity tables over the reference channel's field, with global fallback.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SectionTables {
    /// Sections along x and y.
    pub grid: (usize, usize),
    /// Field size (nm) covered by the grid.
    pub field_nm: (f64, f64),
    /// One table per section (row-major, y then x); `None` = use the global table.
    pub tables: Vec<Option<ZTable>>,
    /// Beads that fell in each section.
    pub beads: Vec<usize>,
}

impl SectionTables {
    /// Depth at reference position `(x, y)` (nm) for disparity `d`: bilinear blend of the section tables
    /// (global where a section has none) between section centres.
    pub fn z_of(&self, global: &ZTable, x_nm: f64, y_nm: f64, d_nm: f64) -> ZLookup {
        let (nx, ny) = self.grid;
        if nx == 0 || ny == 0 || self.tables.len() != nx * ny {
            return global.z_of(d_nm);
        }
        let fx = (x_nm / self.field_nm.0 * nx as f64 - 0.5).clamp(0.0, (nx - 1) as f64);
        let fy = (y_nm / self.field_nm.1 * ny as f64 - 0.5).clamp(0.0, (ny - 1) as f64);
        let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
        let (tx, ty) = (fx - ix as f64, fy - iy as f64);
        let mut z = 0.0;
        let mut slope = 0.0;
        let mut clamped = false;
        for (dy, wy) in [(0usize, 1.0 - ty), (1, ty)] {
            for (dx, wx) in [(0usize, 1.0 - tx), (1, tx)] {
                let w = wx * wy;
                if w == 0.0 {
                    continue;
                }
                let (jx, jy) = ((ix + dx).min(nx - 1), (iy + dy).min(ny - 1));
                let t = self.tables[jy * nx + jx].as_ref().unwrap_or(global);
                let r = t.z_of(d_nm);
                z += w * r.z_nm;
                slope += w * r.slope;
                clamped |= r.clamped;
            }
        }
        ZLookup {
            z_nm: z,
            slope,
            clamped,
        }
    }

    /// Index of the section containing `(x, y)`.
    pub fn section_of(&self, x_nm: f64, y_nm: f64) -> usize {
        let (nx, ny) = self.grid;
        let ix = ((x_nm / self.field_nm.0 * nx as f64).floor().max(0.0) as usize)
            .min(nx.saturating_sub(1));
        let iy = ((y_nm / self.field_nm.1 * ny as f64).floor().max(0.0) as usize)
            .min(ny.saturating_sub(1));
        iy * nx + ix
    }
}

/// A channel's lateral translation versus depth relative to its turning point (px, channel axes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LateralTable {
    /// x translation (px) as a function of z (nm).
    pub x: Curve,
    /// y translation (px) as a function of z (nm).
    pub y: Curve,
    /// Depth of the turning point (nm), where the translation is zero.
    pub turning_point_nm: f64,
}

impl LateralTable {
    /// Translation (px) at depth `z_nm`.
    pub fn shift_px(&self, z_nm: f64) -> (f64, f64) {
        (self.x.eval(z_nm), self.y.eval(z_nm))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poly_fit_eval_deriv() {
        let x: Vec<f64> = (0..50).map(|i| -5000.0 + 200.0 * i as f64).collect();
        let y: Vec<f64> = x.iter().map(|&v| 3.0 + 0.15 * v + 2e-6 * v * v).collect();
        let p = Poly::fit(&x, &y, None, 2).unwrap();
        for &v in &[-4000.0, 0.0, 3333.0] {
            assert!((p.eval(v) - (3.0 + 0.15 * v + 2e-6 * v * v)).abs() < 1e-8);
            assert!((p.deriv(v) - (0.15 + 4e-6 * v)).abs() < 1e-10);
        }
    }

    #[test]
    fn cv_prefers_the_true_degree() {
        // Cubic truth with noise: CV must not pick a line, and must not overfit to 5 without gain.
        let mut s = 12345u64;
        let mut noise = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0
        };
        let x: Vec<f64> = (0..200).map(|i| -10.0 + 0.1 * i as f64).collect();
        let y: Vec<f64> = x
            .iter()
            .map(|&v| 2.0 * v + 0.05 * v * v * v + 0.5 * noise())
            .collect();
        let (deg, _) = select_degree(&x, &y, &[1, 2, 3, 4, 5], 5).unwrap();
        assert!(deg == 3 || deg == 4, "picked degree {deg}");
    }

    #[test]
    fn table_inverts_and_clamps() {
        let z: Vec<f64> = (0..201).map(|i| -10000.0 + 100.0 * i as f64).collect();
        let d: Vec<f64> = z.iter().map(|&v| 0.15 * v + 1e-6 * v * v).collect();
        let t = fit_table(
            &z,
            &d,
            &[CurveSpec::Poly(1), CurveSpec::Poly(2), CurveSpec::Poly(3)],
            0.0,
            -10000.0,
            10000.0,
            0.2,
        )
        .unwrap();
        for &zz in &[-9000.0, -1234.5, 0.0, 7777.0] {
            let r = t.z_of(0.15 * zz + 1e-6 * zz * zz);
            assert!((r.z_nm - zz).abs() < 1e-3 && !r.clamped, "{zz}: {r:?}");
        }
        let r = t.z_of(1e9);
        assert!(r.clamped && (r.z_nm - t.z_range_nm.1).abs() < 1e-9);
        // The range stops where the slope falls below 20 % of the central slope: 0.15 + 2e-6 z ≥ 0.03.
        assert!(t.z_range_nm.0 >= -10000.0 - 1e-6);
        let d2: Vec<f64> = z.iter().map(|&v| 0.15 * v + 1.2e-5 * v * v).collect();
        let t2 = fit_table(&z, &d2, &[CurveSpec::Poly(2)], 0.0, -10000.0, 10000.0, 0.2).unwrap();
        // Slope 0.15 + 2.4e-5 z hits 0.03 at z = −5000.
        assert!(
            (t2.z_range_nm.0 + 5000.0).abs() < 20.0,
            "{:?}",
            t2.z_range_nm
        );
    }

    #[test]
    fn spline_captures_wiggles_and_cv_prefers_it() {
        // A linear disparity with a ±20 nm ripple of 3.5 µm period (as deconvolution artefacts produce): the
        // splines must win the cross-validation and follow the ripple to < 2 nm; a cubic cannot.
        let z: Vec<f64> = (0..201).map(|i| -10000.0 + 100.0 * i as f64).collect();
        let f = |v: f64| 0.16 * v + 20.0 * (2.0 * std::f64::consts::PI * v / 3500.0).sin();
        let d: Vec<f64> = z.iter().map(|&v| f(v)).collect();
        let (spec, cv) = select_curve(&z, &d, &default_table_specs(), 5).unwrap();
        assert!(
            matches!(spec, CurveSpec::Spline(h) if h <= 1000.0),
            "{spec:?}"
        );
        assert!(cv < 2.0, "cv {cv}");
        let c = Curve::fit(&z, &d, spec).unwrap();
        for &v in &[-8765.0, -123.0, 4321.0] {
            assert!((c.eval(v) - f(v)).abs() < 2.0);
            let num = (c.eval(v + 1.0) - c.eval(v - 1.0)) / 2.0;
            assert!((c.deriv(v) - num).abs() < 1e-6);
        }
        let mut c2 = c.clone();
        c2.offset(5.0);
        assert!((c2.eval(100.0) - c.eval(100.0) - 5.0).abs() < 1e-9);
    }

    #[test]
    fn sections_blend_and_fall_back() {
        let z: Vec<f64> = (0..101).map(|i| -5000.0 + 100.0 * i as f64).collect();
        let mk = |off: f64| {
            let d: Vec<f64> = z.iter().map(|&v| 0.2 * v + off).collect();
            fit_table(&z, &d, &[CurveSpec::Poly(1)], 0.0, -5000.0, 5000.0, 0.2).unwrap()
        };
        let global = mk(0.0);
        let s = SectionTables {
            grid: (2, 1),
            field_nm: (2000.0, 1000.0),
            tables: vec![Some(mk(100.0)), None],
            beads: vec![5, 0],
        };
        // At the left section centre (500, 500): the left table (offset 100 → z shifted by −500).
        let r = s.z_of(&global, 500.0, 500.0, 200.0);
        assert!((r.z_nm - 500.0).abs() < 1e-6, "{r:?}");
        // At the right centre: global.
        let r = s.z_of(&global, 1500.0, 500.0, 200.0);
        assert!((r.z_nm - 1000.0).abs() < 1e-6, "{r:?}");
        // Midway: the blend.
        let r = s.z_of(&global, 1000.0, 500.0, 200.0);
        assert!((r.z_nm - 750.0).abs() < 1e-6, "{r:?}");
        assert_eq!(s.section_of(1999.0, 10.0), 1);
    }
}
