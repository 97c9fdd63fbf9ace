//! Smooth channel maps chosen by cross-validation: global polynomials and thin-plate splines.
//!
//! The map between the two channels of a biplane instrument is a smooth function of the field: a global
//! affine part plus the relay optics' distortion (radial, decentring, tilt), which is low-order polynomial
//! across a camera chip. A piecewise-affine map over the beads' triangulation cannot represent curvature
//! between its vertices and extrapolates by the global affine outside their hull, so with tens of beads it
//! is limited to a residual of the order of the distortion's curvature over one triangle. This module fits
//! the smooth alternatives from the same control points and lets the data choose:
//!
//! * [`MapModel::Polynomial`] of total degree 1 (affine), 2 or 3, least squares in coordinates normalised
//!   to the control points' bounding box;
//! * [`MapModel::ThinPlate`]: a thin-plate spline `f(p) = a + B·p + Σᵢ wᵢ U(|p − pᵢ|)`, `U(r) = r² ln r`,
//!   with smoothing `λ` (the bending energy's weight; `λ = 0` interpolates the control points exactly).
//!
//! [`select`] refits every candidate without each control point in turn (leave-one-out, LOO) and keeps the
//! candidate with the smallest LOO rms error; a simpler candidate is preferred when its error is within
//! [`SIMPLER_WITHIN`] of the best. The LOO errors are reported separately for control points inside the
//! hull of the others (interpolation) and on it (extrapolation), because a map is used across the whole
//! field. Every model is a linear smoother — a prediction is a weighted sum `Σᵢ sᵢ(p)·dstᵢ` of the control
//! points — so [`SmoothMap::predicted_error`] gives the map's own 1σ error anywhere in the field from the
//! weights and the per-point noise that the LOO errors imply.
//!
//! Units: the maps are unit-agnostic; CKM uses channel coordinates in px (pixel centres at `c + 0.5`).

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// A simpler model is chosen over the best one when its LOO rms is within this factor of the best's.
pub const SIMPLER_WITHIN: f64 = 1.05;

/// Leave-one-out errors within this of each other are ties whatever their ratio (px; rounding-level
/// differences on exact data must not pick a more complex model).
pub const TIE_PX: f64 = 1e-6;

/// Smoothing weights tried for thin-plate splines (relative to the mean kernel magnitude; 0 = interpolate).
const TPS_LAMBDAS: [f64; 7] = [0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1];

/// Errors of fitting a smooth map.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SmoothMapError {
    /// Too few control points for the model.
    #[error("{model} needs at least {needed} control points, got {got}")]
    TooFewPoints {
        /// The model.
        model: String,
        /// Points needed.
        needed: usize,
        /// Points given.
        got: usize,
    },
    /// Source and destination lists differ in length, or a coordinate is not finite.
    #[error("control points: {0}")]
    Input(String),
    /// The normal equations are singular (e.g. collinear control points).
    #[error("{0}: the control points do not determine the map (collinear or duplicated?)")]
    Singular(String),
}

/// A smooth map model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MapModel {
    /// Polynomial of total degree `degree` (1 = affine, 2, 3) in both output coordinates.
    Polynomial {
        /// Total degree.
        degree: u8,
    },
    /// Thin-plate spline with smoothing `lambda` (dimensionless; 0 interpolates).
    ThinPlate {
        /// Smoothing weight.
        lambda: f64,
    },
}

impl MapModel {
    /// Short name, e.g. `polynomial-2`, `thin-plate(λ=1e-4)`.
    pub fn name(&self) -> String {
        match self {
            Self::Polynomial { degree: 1 } => "affine".into(),
            Self::Polynomial { degree } => format!("polynomial-{degree}"),
            Self::ThinPlate { lambda } => format!("thin-plate(λ={lambda:e})"),
        }
    }

    /// Number of coefficients per output coordinate for `n` control points.
    pub fn parameters(&self, n: usize) -> usize {
        match self {
            Self::Polynomial { degree } => poly_terms(*degree),
            Self::ThinPlate { .. } => n + 3,
        }
    }

    /// Fewest control points with which the model can be fitted and cross-validated.
    pub fn min_points(&self) -> usize {
        match self {
            // One more than the coefficients so that leaving one out still determines the fit, and
            // 1.5× so that the LOO error is not dominated by a barely determined fit.
            Self::Polynomial { degree } => (poly_terms(*degree) * 3).div_ceil(2) + 1,
            Self::ThinPlate { .. } => 6,
        }
    }

    /// Complexity rank for preferring simpler models (affine < quadratic < cubic < spline; more
    /// smoothing is simpler).
    pub(crate) fn complexity(&self) -> (u8, f64) {
        match self {
            Self::Polynomial { degree } => (*degree, 0.0),
            Self::ThinPlate { lambda } => (4, -lambda),
        }
    }
}

fn poly_terms(degree: u8) -> usize {
    let d = degree as usize;
    (d + 1) * (d + 2) / 2
}

/// Coordinate normalisation: `u = (x − cx)/s`, `v = (y − cy)/s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct Frame {
    cx: f64,
    cy: f64,
    s: f64,
}

impl Frame {
    fn of(src: &[(f64, f64)]) -> Self {
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for &(x, y) in src {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        let s = 0.5 * (x1 - x0).max(y1 - y0);
        Self {
            cx: 0.5 * (x0 + x1),
            cy: 0.5 * (y0 + y1),
            s: if s > 0.0 { s } else { 1.0 },
        }
    }

    fn norm(&self, x: f64, y: f64) -> (f64, f64) {
        ((x - self.cx) / self.s, (y - self.cy) / self.s)
    }
}

/// The stored form of a [`SmoothMap`]: its model, normalisation, coefficients, control points and the noise
/// scale of its predicted error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SmoothMapParts {
    /// The model.
    pub model: MapModel,
    /// Source control points (px).
    pub src: Vec<(f64, f64)>,
    /// Destination control points (px).
    pub dst: Vec<(f64, f64)>,
    /// Per-point noise of the destination positions (px, 1σ per coordinate) implied by the LOO errors.
    pub noise_px: f64,
}

/// A fitted smooth map (see the module docs).
#[derive(Debug, Clone)]
pub struct SmoothMap {
    model: MapModel,
    frame: Frame,
    src: Vec<(f64, f64)>,
    dst: Vec<(f64, f64)>,
    /// Coefficients: rows = basis functions, columns = (x, y).
    coef: DMatrix<f64>,
    /// Influence of each control point on a prediction: rows = basis functions, columns = points.
    influence: DMatrix<f64>,
    hull: Vec<(f64, f64)>,
    noise_px: f64,
}

/// Where a point maps and whether it is inside the control points' convex hull (interpolated) or outside
/// (extrapolated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmoothPoint {
    /// Mapped x (px).
    pub x: f64,
    /// Mapped y (px).
    pub y: f64,
    /// Inside the control points' convex hull.
    pub inside: bool,
}

/// Basis functions (and their x, y derivatives when `d` is given) at normalised `(u, v)`.
fn basis(
    model: &MapModel,
    frame: &Frame,
    ctrl: &[(f64, f64)],
    u: f64,
    v: f64,
    out: &mut Vec<f64>,
    d: Option<(&mut Vec<f64>, &mut Vec<f64>)>,
) {
    out.clear();
    let mut grads = d;
    if let Some((dx, dy)) = grads.as_mut() {
        dx.clear();
        dy.clear();
    }
    let mut push =
        |f: f64, fx: f64, fy: f64, grads: &mut Option<(&mut Vec<f64>, &mut Vec<f64>)>| {
            out.push(f);
            if let Some((dx, dy)) = grads.as_mut() {
                dx.push(fx);
                dy.push(fy);
            }
        };
    match model {
        MapModel::Polynomial { degree } => {
            for total in 0..=*degree as i32 {
                for j in 0..=total {
                    let i = total - j;
                    // u^i v^j
                    let f = u.powi(i) * v.powi(j);
                    let fx = if i > 0 {
                        i as f64 * u.powi(i - 1) * v.powi(j)
                    } else {
                        0.0
                    };
                    let fy = if j > 0 {
                        j as f64 * u.powi(i) * v.powi(j - 1)
                    } else {
                        0.0
                    };
                    push(f, fx, fy, &mut grads);
                }
            }
        }
        MapModel::ThinPlate { .. } => {
            for &(px, py) in ctrl {
                let (pu, pv) = frame.norm(px, py);
                let (du, dv) = (u - pu, v - pv);
                let r2 = du * du + dv * dv;
                if r2 > 0.0 {
                    let l = r2.ln();
                    // U = r² ln r = ½ r² ln r²;  ∂U/∂u = du (ln r² + 1)
                    push(0.5 * r2 * l, du * (l + 1.0), dv * (l + 1.0), &mut grads);
                } else {
                    push(0.0, 0.0, 0.0, &mut grads);
                }
            }
            push(1.0, 0.0, 0.0, &mut grads);
            push(u, 1.0, 0.0, &mut grads);
            push(v, 0.0, 1.0, &mut grads);
        }
    }
}

/// Coefficients of `model` fitted to control points `src` with right-hand sides `rhs` (rows = points,
/// columns = outputs).
fn solve(
    model: &MapModel,
    frame: &Frame,
    src: &[(f64, f64)],
    rhs: &DMatrix<f64>,
) -> Result<DMatrix<f64>, SmoothMapError> {
    let n = src.len();
    let mut row = Vec::new();
    match model {
        MapModel::Polynomial { .. } => {
            let k = model.parameters(n);
            let mut a = DMatrix::<f64>::zeros(n, k);
            for (i, &(x, y)) in src.iter().enumerate() {
                let (u, v) = frame.norm(x, y);
                basis(model, frame, src, u, v, &mut row, None);
                for (j, b) in row.iter().enumerate() {
                    a[(i, j)] = *b;
                }
            }
            let svd = a.svd(true, true);
            let smax = svd.singular_values.max();
            if svd.singular_values.min() <= 1e-10 * smax {
                return Err(SmoothMapError::Singular(model.name()));
            }
            svd.solve(rhs, 0.0)
                .map_err(|_| SmoothMapError::Singular(model.name()))
        }
        MapModel::ThinPlate { lambda } => {
            let m = n + 3;
            let mut a = DMatrix::<f64>::zeros(m, m);
            let mut kmean = 0.0;
            for (i, &(x, y)) in src.iter().enumerate() {
                let (u, v) = frame.norm(x, y);
                basis(model, frame, src, u, v, &mut row, None);
                for (j, b) in row.iter().enumerate() {
                    a[(i, j)] = *b;
                }
                kmean += row[..n].iter().map(|b| b.abs()).sum::<f64>();
                // Side constraints Pᵀw = 0.
                for j in 0..3 {
                    a[(n + j, i)] = row[n + j];
                }
            }
            kmean /= (n * n) as f64;
            for i in 0..n {
                a[(i, i)] += lambda * kmean.max(1e-12) * n as f64;
            }
            let mut b = DMatrix::<f64>::zeros(m, rhs.ncols());
            b.view_mut((0, 0), (n, rhs.ncols())).copy_from(rhs);
            let lu = a.lu();
            lu.solve(&b)
                .ok_or_else(|| SmoothMapError::Singular(model.name()))
        }
    }
}

fn check_points(src: &[(f64, f64)], dst: &[(f64, f64)]) -> Result<(), SmoothMapError> {
    if src.len() != dst.len() {
        return Err(SmoothMapError::Input(format!(
            "{} source and {} destination points",
            src.len(),
            dst.len()
        )));
    }
    if src
        .iter()
        .chain(dst)
        .any(|p| !(p.0.is_finite() && p.1.is_finite()))
    {
        return Err(SmoothMapError::Input("a coordinate is not finite".into()));
    }
    Ok(())
}

impl SmoothMap {
    /// Fit `model` to control points `src → dst`.
    ///
    /// # Errors
    /// Too few points for the model, mismatched lists, non-finite coordinates, degenerate geometry.
    pub fn fit(
        model: MapModel,
        src: &[(f64, f64)],
        dst: &[(f64, f64)],
    ) -> Result<Self, SmoothMapError> {
        check_points(src, dst)?;
        let n = src.len();
        let needed = match model {
            MapModel::Polynomial { .. } => model.parameters(n),
            MapModel::ThinPlate { .. } => 4,
        };
        if n < needed {
            return Err(SmoothMapError::TooFewPoints {
                model: model.name(),
                needed,
                got: n,
            });
        }
        let frame = Frame::of(src);
        let mut rhs = DMatrix::<f64>::zeros(n, 2 + n);
        for (i, &(x, y)) in dst.iter().enumerate() {
            rhs[(i, 0)] = x;
            rhs[(i, 1)] = y;
            rhs[(i, 2 + i)] = 1.0;
        }
        let all = solve(&model, &frame, src, &rhs)?;
        let coef = all.columns(0, 2).into_owned();
        let influence = all.columns(2, n).into_owned();
        Ok(Self {
            model,
            frame,
            src: src.to_vec(),
            dst: dst.to_vec(),
            coef,
            influence,
            hull: convex_hull(src),
            noise_px: f64::NAN,
        })
    }

    /// Rebuild a map from its stored parts.
    ///
    /// # Errors
    /// As [`SmoothMap::fit`].
    pub fn from_parts(parts: &SmoothMapParts) -> Result<Self, SmoothMapError> {
        let mut m = Self::fit(parts.model, &parts.src, &parts.dst)?;
        m.noise_px = parts.noise_px;
        Ok(m)
    }

    /// The stored form.
    pub fn to_parts(&self) -> SmoothMapParts {
        SmoothMapParts {
            model: self.model,
            src: self.src.clone(),
            dst: self.dst.clone(),
            noise_px: self.noise_px,
        }
    }

    /// The model.
    pub fn model(&self) -> MapModel {
        self.model
    }

    /// Per-point noise (px, 1σ per coordinate) used by [`Self::predicted_error`]; NaN until [`select`] sets it.
    pub fn noise_px(&self) -> f64 {
        self.noise_px
    }

    fn basis_at(
        &self,
        x: f64,
        y: f64,
        out: &mut Vec<f64>,
        d: Option<(&mut Vec<f64>, &mut Vec<f64>)>,
    ) {
        let (u, v) = self.frame.norm(x, y);
        basis(&self.model, &self.frame, &self.src, u, v, out, d);
    }

    /// Value and (with `grad`) normalised-coordinate derivatives of the map at `(x, y)`, evaluated term by
    /// term without buffers: `(x', y', ∂(x', y')/∂u, ∂(x', y')/∂v)`.
    fn eval(&self, x: f64, y: f64, grad: bool) -> ((f64, f64), (f64, f64), (f64, f64)) {
        let (u, v) = self.frame.norm(x, y);
        let (mut f, mut fu, mut fv) = ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0));
        let mut add = |k: usize, b: f64, bu: f64, bv: f64| {
            let (cx, cy) = (self.coef[(k, 0)], self.coef[(k, 1)]);
            f.0 += b * cx;
            f.1 += b * cy;
            fu.0 += bu * cx;
            fu.1 += bu * cy;
            fv.0 += bv * cx;
            fv.1 += bv * cy;
        };
        match self.model {
            MapModel::Polynomial { degree } => {
                let mut k = 0;
                for total in 0..=degree as i32 {
                    for j in 0..=total {
                        let i = total - j;
                        let b = u.powi(i) * v.powi(j);
                        let (bu, bv) = if grad {
                            (
                                if i > 0 {
                                    i as f64 * u.powi(i - 1) * v.powi(j)
                                } else {
                                    0.0
                                },
                                if j > 0 {
                                    j as f64 * u.powi(i) * v.powi(j - 1)
                                } else {
                                    0.0
                                },
                            )
                        } else {
                            (0.0, 0.0)
                        };
                        add(k, b, bu, bv);
                        k += 1;
                    }
                }
            }
            MapModel::ThinPlate { .. } => {
                let n = self.src.len();
                for (k, &(px, py)) in self.src.iter().enumerate() {
                    let (pu, pv) = self.frame.norm(px, py);
                    let (du, dv) = (u - pu, v - pv);
                    let r2 = du * du + dv * dv;
                    if r2 > 0.0 {
                        let l = r2.ln();
                        add(k, 0.5 * r2 * l, du * (l + 1.0), dv * (l + 1.0));
                    }
                }
                add(n, 1.0, 0.0, 0.0);
                add(n + 1, u, 1.0, 0.0);
                add(n + 2, v, 0.0, 1.0);
            }
        }
        (f, fu, fv)
    }

    /// Map a source point (px).
    pub fn apply(&self, x: f64, y: f64) -> SmoothPoint {
        let ((mx, my), _, _) = self.eval(x, y, false);
        SmoothPoint {
            x: mx,
            y: my,
            inside: inside_hull(&self.hull, x, y),
        }
    }

    /// Jacobian `[[∂x'/∂x, ∂x'/∂y], [∂y'/∂x, ∂y'/∂y]]` at a source point.
    pub fn jacobian(&self, x: f64, y: f64) -> [[f64; 2]; 2] {
        let (_, fu, fv) = self.eval(x, y, true);
        // Derivatives were taken in normalised coordinates.
        let s = self.frame.s;
        [[fu.0 / s, fv.0 / s], [fu.1 / s, fv.1 / s]]
    }

    /// Set the per-point noise of [`Self::predicted_error`] from leave-one-out errors of this model on its
    /// control points: `noise² = mean(errᵢ² / (2·(1 + gainᵢ)))` (two coordinates per error; `gainᵢ` the
    /// left-out prediction's noise gain).
    pub fn set_noise_from_loo(&mut self, points: &[LooPoint]) {
        let noise2 = points
            .iter()
            .map(|p| p.error_px * p.error_px / (2.0 * (1.0 + p.gain)))
            .sum::<f64>()
            / points.len().max(1) as f64;
        self.noise_px = noise2.sqrt();
    }

    /// Weights `sᵢ(p)` of each control point in the prediction at `(x, y)`.
    pub fn weights(&self, x: f64, y: f64) -> Vec<f64> {
        let mut b = Vec::new();
        self.basis_at(x, y, &mut b, None);
        (0..self.src.len())
            .map(|i| {
                b.iter()
                    .enumerate()
                    .map(|(j, v)| v * self.influence[(j, i)])
                    .sum()
            })
            .collect()
    }

    /// The map's own error at `(x, y)` (px, 1σ per coordinate): the control points' noise propagated through
    /// the weights, `noise · ‖s(p)‖`. NaN before [`select`] has estimated the noise.
    pub fn predicted_error(&self, x: f64, y: f64) -> f64 {
        let w = self.weights(x, y);
        self.noise_px * w.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

/// Leave-one-out error of one control point: the distance between its destination and the prediction of the
/// map fitted without it, and whether it lies inside the hull of the others.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LooPoint {
    /// Error (px).
    pub error_px: f64,
    /// Inside the convex hull of the other control points (the left-out map interpolates there).
    pub interior: bool,
    /// `‖s₋ᵢ(pᵢ)‖²`: how much the left-out map's prediction amplifies the others' noise.
    pub gain: f64,
}

/// The cross-validation result of one candidate model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelScore {
    /// The model.
    pub model: MapModel,
    /// LOO rms error over all points (px).
    pub loo_rms_px: f64,
    /// LOO rms over interior points (px; NaN if none).
    pub loo_interior_rms_px: f64,
    /// LOO rms over hull points (px; NaN if none).
    pub loo_hull_rms_px: f64,
    /// Per point.
    pub points: Vec<LooPoint>,
}

/// Root mean square of `v` (NaN when empty).
pub(crate) fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x * x;
        n += 1;
    }
    if n == 0 {
        f64::NAN
    } else {
        (s / n as f64).sqrt()
    }
}

/// Leave-one-out cross-validation of `model` on `src → dst`.
///
/// # Errors
/// Too few points (fewer than [`MapModel::min_points`]), or a left-out fit is degenerate.
pub fn cross_validate(
    model: MapModel,
    src: &[(f64, f64)],
    dst: &[(f64, f64)],
) -> Result<ModelScore, SmoothMapError> {
    check_points(src, dst)?;
    let n = src.len();
    if n < model.min_points() {
        return Err(SmoothMapError::TooFewPoints {
            model: model.name(),
            needed: model.min_points(),
            got: n,
        });
    }
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        let s: Vec<(f64, f64)> = src
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, p)| *p)
            .collect();
        let d: Vec<(f64, f64)> = dst
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, p)| *p)
            .collect();
        let m = SmoothMap::fit(model, &s, &d)?;
        let p = m.apply(src[i].0, src[i].1);
        let gain = m.weights(src[i].0, src[i].1).iter().map(|v| v * v).sum();
        points.push(LooPoint {
            error_px: (p.x - dst[i].0).hypot(p.y - dst[i].1),
            interior: p.inside,
            gain,
        });
    }
    Ok(ModelScore {
        model,
        loo_rms_px: rms(points.iter().map(|p| p.error_px)),
        loo_interior_rms_px: rms(points.iter().filter(|p| p.interior).map(|p| p.error_px)),
        loo_hull_rms_px: rms(points.iter().filter(|p| !p.interior).map(|p| p.error_px)),
        points,
    })
}

/// The default candidates: affine, quadratic, cubic and thin-plate splines over a range of smoothing.
pub fn default_candidates() -> Vec<MapModel> {
    let mut v = vec![
        MapModel::Polynomial { degree: 1 },
        MapModel::Polynomial { degree: 2 },
        MapModel::Polynomial { degree: 3 },
    ];
    v.extend(
        TPS_LAMBDAS
            .iter()
            .map(|&lambda| MapModel::ThinPlate { lambda }),
    );
    v
}

/// Fit every candidate that the number of points allows, cross-validate each, and return the chosen map
/// (smallest LOO rms, or a simpler one within [`SIMPLER_WITHIN`] of it) with every candidate's score.
/// The chosen map's noise scale for [`SmoothMap::predicted_error`] is set from its LOO errors:
/// `noise² = mean(errᵢ² / (2·(1 + gainᵢ)))` (two coordinates per error).
///
/// # Errors
/// No candidate can be fitted (fewer than 4 points, or degenerate geometry).
pub fn select(
    candidates: &[MapModel],
    src: &[(f64, f64)],
    dst: &[(f64, f64)],
) -> Result<(SmoothMap, Vec<ModelScore>), SmoothMapError> {
    check_points(src, dst)?;
    let mut scores: Vec<ModelScore> = candidates
        .iter()
        .filter_map(|&m| cross_validate(m, src, dst).ok())
        .filter(|s| s.loo_rms_px.is_finite())
        .collect();
    if scores.is_empty() {
        return Err(SmoothMapError::TooFewPoints {
            model: "every candidate map".into(),
            needed: candidates.iter().map(|m| m.min_points()).min().unwrap_or(4),
            got: src.len(),
        });
    }
    let best = scores
        .iter()
        .map(|s| s.loo_rms_px)
        .fold(f64::INFINITY, f64::min);
    let chosen = scores
        .iter()
        .filter(|s| s.loo_rms_px <= SIMPLER_WITHIN * best + TIE_PX)
        .min_by(|a, b| {
            let (ca, cb) = (a.model.complexity(), b.model.complexity());
            ca.0.cmp(&cb.0).then(ca.1.total_cmp(&cb.1))
        })
        .cloned()
        .unwrap_or_else(|| scores[0].clone());
    let mut map = SmoothMap::fit(chosen.model, src, dst)?;
    map.set_noise_from_loo(&chosen.points);
    scores.sort_by(|a, b| a.loo_rms_px.total_cmp(&b.loo_rms_px));
    Ok((map, scores))
}

/// Convex hull (counter-clockwise in a y-up sense, monotone chain) of a point set.
fn convex_hull(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut p: Vec<(f64, f64)> = points.to_vec();
    p.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut lower: Vec<(f64, f64)> = Vec::new();
    for &q in &p {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], q) <= 0.0 {
            lower.pop();
        }
        lower.push(q);
    }
    let mut upper: Vec<(f64, f64)> = Vec::new();
    for &q in p.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], q) <= 0.0 {
            upper.pop();
        }
        upper.push(q);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// Whether `(x, y)` lies inside (or on) a convex polygon given counter-clockwise.
fn inside_hull(hull: &[(f64, f64)], x: f64, y: f64) -> bool {
    if hull.len() < 3 {
        return false;
    }
    let scale = hull
        .iter()
        .map(|p| p.0.abs().max(p.1.abs()))
        .fold(1.0, f64::max);
    let eps = 1e-9 * scale * scale;
    (0..hull.len()).all(|i| {
        let a = hull[i];
        let b = hull[(i + 1) % hull.len()];
        (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0) >= -eps
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A similarity plus radial and decentring distortion (the kind of map a relay's optics makes), in px.
    fn distortion(p: (f64, f64)) -> (f64, f64) {
        let (c, r) = ((64.0, 64.0), 64.0);
        let (qx, qy) = (p.0 - c.0, p.1 - c.1);
        let (s, th) = (0.993, -0.4f64.to_radians());
        let rx = s * (th.cos() * qx - th.sin() * qy);
        let ry = s * (th.sin() * qx + th.cos() * qy);
        let k = -0.0015 * (qx * qx + qy * qy) / (r * r);
        (
            c.0 + 2.1 + rx + k * qx - 0.3 * (qy / r).powi(2),
            c.1 - 1.4 + ry + k * qy + 0.35 * (qx / r).powi(2),
        )
    }

    fn scattered(n: usize, seed: u64) -> Vec<(f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| (rng.gen_range(8.0..120.0), rng.gen_range(8.0..120.0)))
            .collect()
    }

    #[test]
    fn polynomials_reproduce_maps_of_their_degree_exactly() {
        let src = scattered(25, 1);
        let dst: Vec<_> = src.iter().map(|&p| distortion(p)).collect();
        let m = SmoothMap::fit(MapModel::Polynomial { degree: 3 }, &src, &dst).unwrap();
        for &p in &scattered(50, 2) {
            let q = m.apply(p.0, p.1);
            let t = distortion(p);
            assert!(
                (q.x - t.0).abs() < 1e-9 && (q.y - t.1).abs() < 1e-9,
                "{q:?} vs {t:?}"
            );
        }
        let cv = cross_validate(MapModel::Polynomial { degree: 3 }, &src, &dst).unwrap();
        assert!(cv.loo_rms_px < 1e-8, "{}", cv.loo_rms_px);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let src = scattered(20, 3);
        let dst: Vec<_> = src.iter().map(|&p| distortion(p)).collect();
        for model in [
            MapModel::Polynomial { degree: 2 },
            MapModel::ThinPlate { lambda: 1e-4 },
        ] {
            let m = SmoothMap::fit(model, &src, &dst).unwrap();
            for &(x, y) in &[(30.0, 40.0), (70.5, 90.25), (100.0, 20.0)] {
                let j = m.jacobian(x, y);
                let h = 1e-5;
                let (a, b) = (m.apply(x + h, y), m.apply(x - h, y));
                let (c, d) = (m.apply(x, y + h), m.apply(x, y - h));
                let fd = [
                    [(a.x - b.x) / (2.0 * h), (c.x - d.x) / (2.0 * h)],
                    [(a.y - b.y) / (2.0 * h), (c.y - d.y) / (2.0 * h)],
                ];
                for r in 0..2 {
                    for k in 0..2 {
                        assert!(
                            (j[r][k] - fd[r][k]).abs() < 1e-6,
                            "{model:?} {j:?} vs {fd:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn thin_plate_interpolates_without_smoothing_and_weights_sum_to_one() {
        let src = scattered(15, 4);
        let dst: Vec<_> = src.iter().map(|&p| distortion(p)).collect();
        let m = SmoothMap::fit(MapModel::ThinPlate { lambda: 0.0 }, &src, &dst).unwrap();
        for (s, d) in src.iter().zip(&dst) {
            let q = m.apply(s.0, s.1);
            assert!((q.x - d.0).abs() < 1e-8 && (q.y - d.1).abs() < 1e-8);
        }
        // Affine terms are reproduced, so the weights of any linear smoother here sum to 1.
        for model in [
            MapModel::Polynomial { degree: 2 },
            MapModel::ThinPlate { lambda: 1e-3 },
        ] {
            let m = SmoothMap::fit(model, &src, &dst).unwrap();
            let w = m.weights(50.0, 60.0);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{model:?}");
        }
    }

    /// With noisy control points of a smooth distortion, cross-validation prefers a smooth global model over
    /// interpolation, its LOO error is near the noise, and the predicted error at the points is consistent
    /// with the noise that was added.
    #[test]
    fn selection_prefers_smooth_models_and_estimates_the_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let sigma = 0.02;
        let src = scattered(30, 6);
        let dst: Vec<_> = src
            .iter()
            .map(|&p| {
                let t = distortion(p);
                let g = |r: &mut ChaCha8Rng| -> f64 {
                    (0..12).map(|_| r.gen::<f64>()).sum::<f64>() - 6.0
                };
                (t.0 + sigma * g(&mut rng), t.1 + sigma * g(&mut rng))
            })
            .collect();
        let (m, scores) = select(&default_candidates(), &src, &dst).unwrap();
        let affine = scores
            .iter()
            .find(|s| s.model == MapModel::Polynomial { degree: 1 })
            .unwrap();
        let chosen = scores.iter().find(|s| s.model == m.model()).unwrap();
        assert!(chosen.loo_rms_px < 0.5 * affine.loo_rms_px, "{scores:?}");
        // A 2-D error of two N(0, σ²) coordinates has rms σ√2; the refit adds a little.
        assert!(
            chosen.loo_rms_px < 2.0 * sigma * 2f64.sqrt(),
            "{}",
            chosen.loo_rms_px
        );
        assert!(
            (m.noise_px() / sigma - 1.0).abs() < 0.4,
            "noise {} vs {sigma}",
            m.noise_px()
        );
        // The map's own error is well below the per-point noise inside the field and grows outside it.
        let centre = m.predicted_error(64.0, 64.0);
        let corner = m.predicted_error(-20.0, -20.0);
        assert!(centre < 0.6 * sigma && corner > centre, "{centre} {corner}");
        // Away from every point, the true map is recovered to about the predicted error.
        let q = m.apply(64.0, 64.0);
        let t = distortion((64.0, 64.0));
        assert!((q.x - t.0).hypot(q.y - t.1) < 5.0 * centre.max(1e-3));
    }

    #[test]
    fn hull_and_errors() {
        let src = vec![
            (0.0, 0.0),
            (10.0, 0.0),
            (10.0, 10.0),
            (0.0, 10.0),
            (5.0, 5.0),
        ];
        let h = convex_hull(&src);
        assert_eq!(h.len(), 4);
        assert!(
            inside_hull(&h, 5.0, 5.0) && inside_hull(&h, 10.0, 5.0) && !inside_hull(&h, 11.0, 5.0)
        );
        assert!(matches!(
            SmoothMap::fit(MapModel::Polynomial { degree: 3 }, &src, &src),
            Err(SmoothMapError::TooFewPoints { .. })
        ));
        let line: Vec<_> = (0..8).map(|i| (i as f64, 2.0 * i as f64)).collect();
        assert!(matches!(
            SmoothMap::fit(MapModel::Polynomial { degree: 1 }, &line, &line),
            Err(SmoothMapError::Singular(_))
        ));
        assert!(matches!(
            SmoothMap::fit(MapModel::Polynomial { degree: 1 }, &src, &src[..4]),
            Err(SmoothMapError::Input(_))
        ));
    }
}
