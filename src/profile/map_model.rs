//! The channel map a run uses, and how calibration chooses it.
//!
//! Two families describe how channel-1 positions land in channel 2: the piecewise-affine map over the beads'
//! Delaunay triangulation ([`PiecewiseAffine`], exact at the beads, the global affine outside their hull)
//! and the smooth global maps of [`crate::profile::smooth_map`] (polynomials of degree 1–3, thin-plate
//! splines). [`choose`] scores every candidate by leave-one-out cross-validation on the same beads and keeps
//! the one that predicts a left-out bead best, preferring the simpler model when it is within
//! [`SIMPLER_WITHIN`] of the best (or within [`TIE_PX`] of it). The piecewise map's leave-one-out error at a bead on the hull of the others
//! is that of its fallback, the global affine, so that every model is scored on every bead. Errors inside the
//! hull (interpolation) and on it (extrapolation) are reported apart.
//!
//! Units: channel coordinates in px (pixel centres at `c + 0.5`).

use serde::{Deserialize, Serialize};

use crate::profile::channel_map::{MappedPoint, PiecewiseAffine, RegisterError};
use crate::profile::smooth_map::{
    cross_validate, default_candidates, rms, LooPoint, MapModel, SmoothMap, SmoothMapError,
    SmoothMapParts, SIMPLER_WITHIN, TIE_PX,
};
use crate::util::geometry::Affine2;

/// Largest number of Newton steps of [`ChannelMap::inverse_apply`] for smooth maps.
const INVERSE_STEPS: usize = 20;
/// Convergence tolerance of [`ChannelMap::inverse_apply`] (px).
const INVERSE_TOL_PX: f64 = 1e-9;

/// A channel-1 → channel-2 map: piecewise affine or smooth.
#[derive(Debug, Clone)]
pub enum ChannelMap {
    /// Piecewise affine over the fiducials' triangulation (global affine outside it).
    Piecewise(PiecewiseAffine),
    /// A smooth global map, with the global least-squares affine of the same fiducials for coarse pairing.
    Smooth {
        /// The map.
        map: SmoothMap,
        /// Global least-squares affine of the fiducials.
        global: Affine2,
    },
}

impl ChannelMap {
    /// A smooth map with the global affine of its own control points.
    ///
    /// # Errors
    /// The control points do not determine an affine (fewer than 3, or collinear).
    pub fn smooth(map: SmoothMap) -> Result<Self, RegisterError> {
        let parts = map.to_parts();
        let global = Affine2::fit(&parts.src, &parts.dst).ok_or(RegisterError::Collinear)?;
        Ok(Self::Smooth { map, global })
    }

    /// Map a channel-1 point (px) to channel 2; `inside`: within the fiducials' hull (piecewise: inside a
    /// triangle).
    #[inline]
    pub fn apply(&self, x: f64, y: f64) -> MappedPoint {
        match self {
            Self::Piecewise(m) => m.apply(x, y),
            Self::Smooth { map, .. } => {
                let p = map.apply(x, y);
                MappedPoint {
                    x: p.x,
                    y: p.y,
                    inside: p.inside,
                }
            }
        }
    }

    /// Local linear part `[[∂x'/∂x, ∂x'/∂y], [∂y'/∂x, ∂y'/∂y]]` of the map at a channel-1 point.
    pub fn jacobian(&self, x: f64, y: f64) -> [[f64; 2]; 2] {
        match self {
            Self::Piecewise(m) => m.jacobian(x, y),
            Self::Smooth { map, .. } => map.jacobian(x, y),
        }
    }

    /// The global least-squares affine of the fiducials (coarse pairing).
    pub fn global(&self) -> &Affine2 {
        match self {
            Self::Piecewise(m) => m.global(),
            Self::Smooth { global, .. } => global,
        }
    }

    /// Map a channel-2 point back to channel 1. Smooth maps are inverted by Newton's method from the inverse
    /// global affine; `None` if that does not converge (the map folds there) or the affine is singular.
    pub fn inverse_apply(&self, x: f64, y: f64) -> Option<MappedPoint> {
        match self {
            Self::Piecewise(m) => m.inverse_apply(x, y),
            Self::Smooth { map, global } => {
                let (mut u, mut v) = global.inverse()?.apply(x, y);
                for _ in 0..INVERSE_STEPS {
                    let p = map.apply(u, v);
                    let (ex, ey) = (p.x - x, p.y - y);
                    if ex.hypot(ey) < INVERSE_TOL_PX {
                        return Some(MappedPoint {
                            x: u,
                            y: v,
                            inside: p.inside,
                        });
                    }
                    let j = map.jacobian(u, v);
                    let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
                    if !det.is_finite() || det.abs() < 1e-12 {
                        return None;
                    }
                    u -= (j[1][1] * ex - j[0][1] * ey) / det;
                    v -= (-j[1][0] * ex + j[0][0] * ey) / det;
                }
                None
            }
        }
    }

    /// Short name of the model (`piecewise-affine`, `affine`, `polynomial-2`, `thin-plate(λ=…)`).
    pub fn model_name(&self) -> String {
        match self {
            Self::Piecewise(_) => PIECEWISE.into(),
            Self::Smooth { map, .. } => map.model().name(),
        }
    }
}

/// Name of the piecewise-affine model in reports.
pub const PIECEWISE: &str = "piecewise-affine";

/// Leave-one-out score of one candidate map (px).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateScore {
    /// The model's name.
    pub model: String,
    /// RMS leave-one-out error over every bead (px).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub loo_rms_px: f64,
    /// The same over beads inside the hull of the others (px; NaN if none).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub loo_interior_rms_px: f64,
    /// The same over beads on the hull of the others (px; NaN if none).
    #[serde(deserialize_with = "crate::util::nan_serde::f64")]
    pub loo_hull_rms_px: f64,
}

/// The chosen map with every candidate's score.
#[derive(Debug, Clone)]
pub struct MapChoice {
    /// The chosen map.
    pub map: ChannelMap,
    /// Index of the chosen candidate in `scores`.
    pub chosen: usize,
    /// Every candidate that could be fitted, in the order tried.
    pub scores: Vec<CandidateScore>,
    /// Per bead: the chosen model's leave-one-out error (px) and whether the bead is inside the others' hull.
    pub loo: Vec<(f64, bool)>,
    /// The stored form of a chosen smooth map (`None` for the piecewise map).
    pub smooth_parts: Option<SmoothMapParts>,
    /// The piecewise-affine map of the same fiducials (whichever model was chosen).
    pub piecewise: PiecewiseAffine,
    /// Per bead: the global affine's leave-one-out error (px), `None` where the others do not determine one.
    pub affine_loo: Vec<Option<f64>>,
}

/// Complexity rank for preferring simpler models: the smooth models' own order (affine < quadratic < cubic <
/// thin-plate, more smoothing simpler), then the piecewise map (`None`), which has the most parameters.
fn complexity(model: Option<&MapModel>) -> (u8, f64) {
    model.map_or((5, 0.0), MapModel::complexity)
}

/// Choose the channel map for fiducials `src → dst` (px) among the piecewise-affine map and the smooth
/// candidates of [`default_candidates`], by leave-one-out error over every bead (see the module docs).
///
/// # Errors
/// Fewer than 3 points, mismatched lists, non-finite or collinear points (no candidate can be fitted).
pub fn choose(src: &[(f64, f64)], dst: &[(f64, f64)]) -> Result<MapChoice, RegisterError> {
    let piecewise = PiecewiseAffine::fit(src, dst)?;
    let pw = PiecewiseAffine::leave_one_out_residuals(src, dst)?;
    let af = PiecewiseAffine::affine_leave_one_out_residuals(src, dst)?;
    // The piecewise map falls back to the global affine where the left-out bead is outside the others' hull.
    let mut pw_loo: Vec<(f64, bool)> = Vec::with_capacity(src.len());
    for (p, a) in pw.iter().zip(&af) {
        match (p, a) {
            (Some(e), _) => pw_loo.push((*e, true)),
            (None, Some(e)) => pw_loo.push((*e, false)),
            (None, None) => pw_loo.push((f64::NAN, false)),
        }
    }
    let mut scores = Vec::new();
    let mut loos: Vec<Vec<(f64, bool)>> = Vec::new();
    let mut models: Vec<Option<(MapModel, Vec<LooPoint>)>> = Vec::new();
    for m in default_candidates() {
        match cross_validate(m, src, dst) {
            Ok(s) if s.loo_rms_px.is_finite() => {
                scores.push(CandidateScore {
                    model: m.name(),
                    loo_rms_px: s.loo_rms_px,
                    loo_interior_rms_px: s.loo_interior_rms_px,
                    loo_hull_rms_px: s.loo_hull_rms_px,
                });
                loos.push(s.points.iter().map(|p| (p.error_px, p.interior)).collect());
                models.push(Some((m, s.points)));
            }
            // A candidate that needs more beads than there are, or is degenerate here, is not a choice.
            Ok(_) | Err(SmoothMapError::TooFewPoints { .. }) | Err(SmoothMapError::Singular(_)) => {
            }
            Err(SmoothMapError::Input(e)) => return Err(RegisterError::Smooth(e)),
        }
    }
    if pw_loo.iter().all(|(e, _)| e.is_finite()) {
        scores.push(CandidateScore {
            model: PIECEWISE.into(),
            loo_rms_px: rms(pw_loo.iter().map(|p| p.0)),
            loo_interior_rms_px: rms(pw_loo.iter().filter(|p| p.1).map(|p| p.0)),
            loo_hull_rms_px: rms(pw_loo.iter().filter(|p| !p.1).map(|p| p.0)),
        });
        loos.push(pw_loo);
        models.push(None);
    }
    let best = scores
        .iter()
        .map(|s| s.loo_rms_px)
        .fold(f64::INFINITY, f64::min);
    let chosen = (0..scores.len())
        .filter(|&i| scores[i].loo_rms_px <= SIMPLER_WITHIN * best + TIE_PX)
        .min_by(|&i, &j| {
            let (ci, cj) = (
                complexity(models[i].as_ref().map(|m| &m.0)),
                complexity(models[j].as_ref().map(|m| &m.0)),
            );
            ci.0.cmp(&cj.0).then(ci.1.total_cmp(&cj.1))
        })
        // With too few beads for any cross-validation, the piecewise map (exact at the beads) is the map.
        .unwrap_or(usize::MAX);
    if chosen == usize::MAX {
        return Ok(MapChoice {
            map: ChannelMap::Piecewise(piecewise.clone()),
            chosen: 0,
            scores: Vec::new(),
            loo: Vec::new(),
            smooth_parts: None,
            piecewise,
            affine_loo: af,
        });
    }
    let (map, smooth_parts) = match &models[chosen] {
        None => (ChannelMap::Piecewise(piecewise.clone()), None),
        Some((m, points)) => {
            let mut fitted =
                SmoothMap::fit(*m, src, dst).map_err(|e| RegisterError::Smooth(e.to_string()))?;
            fitted.set_noise_from_loo(points);
            let parts = fitted.to_parts();
            (ChannelMap::smooth(fitted)?, Some(parts))
        }
    };
    Ok(MapChoice {
        map,
        chosen,
        scores,
        loo: loos.swap_remove(chosen),
        smooth_parts,
        piecewise,
        affine_loo: af,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A barrel-type distortion plus rotation and shift: smooth but not affine (px).
    fn distort(p: (f64, f64)) -> (f64, f64) {
        let (x, y) = (p.0 - 64.0, p.1 - 64.0);
        let r2 = (x * x + y * y) / (64.0 * 64.0);
        let k = 0.004;
        let (c, s) = (0.02f64.cos(), 0.02f64.sin());
        let (u, v) = (c * x - s * y, s * x + c * y);
        (
            64.0 + 1.3 + u * (1.0 + k * r2),
            64.0 - 0.7 + v * (1.0 + k * r2),
        )
    }

    type Points = Vec<(f64, f64)>;

    fn grid(n: usize, noise: f64, seed: u64) -> (Points, Points) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let src: Vec<(f64, f64)> = (0..n)
            .map(|_| (rng.gen_range(6.0..122.0), rng.gen_range(6.0..122.0)))
            .collect();
        let dst = src
            .iter()
            .map(|&p| {
                let q = distort(p);
                (
                    q.0 + noise * (rng.gen::<f64>() - 0.5) * 12f64.sqrt(),
                    q.1 + noise * (rng.gen::<f64>() - 0.5) * 12f64.sqrt(),
                )
            })
            .collect();
        (src, dst)
    }

    #[test]
    fn a_smooth_distortion_chooses_a_smooth_map_that_beats_piecewise() {
        let (src, dst) = grid(30, 0.01, 3);
        let c = choose(&src, &dst).unwrap();
        let pw = c.scores.iter().find(|s| s.model == PIECEWISE).unwrap();
        let best = &c.scores[c.chosen];
        assert_ne!(best.model, PIECEWISE, "{:?}", c.scores);
        assert!(best.loo_rms_px < 0.5 * pw.loo_rms_px, "{:?}", c.scores);
        // The chosen map reproduces the true distortion across the field, hull included.
        for &(x, y) in &[(10.0, 10.0), (64.0, 64.0), (118.0, 30.0), (40.0, 118.0)] {
            let (tx, ty) = distort((x, y));
            let p = c.map.apply(x, y);
            assert!(
                (p.x - tx).hypot(p.y - ty) < 0.05,
                "({x},{y}): {p:?} vs ({tx},{ty})"
            );
        }
        assert!(c.smooth_parts.is_some());
    }

    #[test]
    fn an_affine_layout_chooses_the_affine() {
        let src: Vec<(f64, f64)> = (0..20)
            .map(|i| (7.0 + 5.9 * i as f64, 9.0 + ((i * 7) % 20) as f64 * 5.5))
            .collect();
        let dst: Vec<(f64, f64)> = src
            .iter()
            .map(|&(x, y)| (1.001 * x + 0.01 * y + 2.0, -0.01 * x + 0.999 * y - 1.0))
            .collect();
        let c = choose(&src, &dst).unwrap();
        assert_eq!(c.scores[c.chosen].model, "affine", "{:?}", c.scores);
        assert_eq!(c.map.model_name(), "affine");
    }

    #[test]
    fn smooth_inverse_round_trips_and_jacobian_matches_differences() {
        let (src, dst) = grid(25, 0.0, 5);
        let m = ChannelMap::smooth(
            SmoothMap::fit(
                crate::profile::smooth_map::MapModel::Polynomial { degree: 3 },
                &src,
                &dst,
            )
            .unwrap(),
        )
        .unwrap();
        for &(x, y) in &[(20.0, 30.0), (100.0, 90.0), (3.0, 125.0)] {
            let p = m.apply(x, y);
            let q = m.inverse_apply(p.x, p.y).unwrap();
            assert!((q.x - x).hypot(q.y - y) < 1e-7, "{q:?} vs ({x},{y})");
            let h = 1e-4;
            let j = m.jacobian(x, y);
            let px = m.apply(x + h, y);
            let py = m.apply(x, y + h);
            let num = [
                [(px.x - p.x) / h, (py.x - p.x) / h],
                [(px.y - p.y) / h, (py.y - p.y) / h],
            ];
            for r in 0..2 {
                for c in 0..2 {
                    assert!((j[r][c] - num[r][c]).abs() < 1e-5, "{j:?} vs {num:?}");
                }
            }
        }
    }

    #[test]
    fn too_few_beads_for_cross_validation_keep_the_piecewise_map() {
        let src = vec![(10.0, 10.0), (100.0, 12.0), (50.0, 90.0)];
        let dst: Vec<(f64, f64)> = src.iter().map(|&p| distort(p)).collect();
        let c = choose(&src, &dst).unwrap();
        assert_eq!(c.map.model_name(), PIECEWISE);
        let p = c.map.apply(src[1].0, src[1].1);
        assert!((p.x - dst[1].0).hypot(p.y - dst[1].1) < 1e-9);
    }
}
