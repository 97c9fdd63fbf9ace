//! Step 5: the bead trajectories of a channel decomposed into a per-bead position and a common per-plane
//! translation `s(z)`; the vertex of a quadratic fit of `s` along its principal direction is the channel's
//! turning point (its focus).

use crate::calibrate::stats::median;
use crate::calibrate::{failed, CalibrateError, Fits, MIN_PLANES};
use crate::profile::ztable::Poly;

/// One channel's common translation per plane (x, y px); `None` where no bead was fitted.
pub(super) type Shifts = Vec<Option<(f64, f64)>>;

/// Turning point (nm, calibration z) of one channel's beads `fits` over the planes at depths `z`, and the
/// channel's common translation per plane.
///
/// # Errors
/// Too few planes with tracked beads, a translation that is not quadratic in z.
pub(super) fn channel_focus(z: &[f64], fits: &Fits) -> Result<(f64, Shifts), CalibrateError> {
    let (_, s) = decompose(fits, z.len());
    let (t, _) = turning_point(z, &s)?;
    Ok((t, s))
}

/// Per-bead positions R_i and common per-plane translation s(k) with p_ik ≈ R_i + s(k) (robust medians,
/// gauge: s has zero median over planes).
fn decompose(fits: &Fits, np: usize) -> (Vec<(f64, f64)>, Shifts) {
    let nb = fits.len();
    let mut r = vec![(0.0, 0.0); nb];
    let mut s: Shifts = vec![Some((0.0, 0.0)); np];
    for _ in 0..8 {
        for i in 0..nb {
            let (xs, ys): (Vec<f64>, Vec<f64>) = (0..np)
                .filter_map(|k| match (fits[i][k], s[k]) {
                    (Some(b), Some(sk)) => Some((b.x - sk.0, b.y - sk.1)),
                    _ => None,
                })
                .unzip();
            r[i] = if xs.is_empty() {
                (f64::NAN, f64::NAN)
            } else {
                (median(&xs), median(&ys))
            };
        }
        for (k, sk) in s.iter_mut().enumerate() {
            let (xs, ys): (Vec<f64>, Vec<f64>) = (0..nb)
                .filter_map(|i| fits[i][k].map(|b| (b.x - r[i].0, b.y - r[i].1)))
                .filter(|p| p.0.is_finite())
                .unzip();
            *sk = if xs.is_empty() {
                None
            } else {
                Some((median(&xs), median(&ys)))
            };
        }
    }
    (r, s)
}

/// Turning point (nm) of a translation curve: vertex of a quadratic fit along its principal direction.
fn turning_point(z: &[f64], s: &[Option<(f64, f64)>]) -> Result<(f64, (f64, f64)), CalibrateError> {
    let pts: Vec<(f64, f64, f64)> = z
        .iter()
        .zip(s)
        .filter_map(|(&zz, p)| p.map(|p| (zz, p.0, p.1)))
        .collect();
    if pts.len() < MIN_PLANES {
        return failed("too few planes with tracked beads to find the turning point");
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.1).sum::<f64>() / n,
        pts.iter().map(|p| p.2).sum::<f64>() / n,
    );
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &pts {
        let (dx, dy) = (p.1 - mx, p.2 - my);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    // Principal eigenvector of [[sxx, sxy], [sxy, syy]].
    let tr = sxx + syy;
    let det = sxx * syy - sxy * sxy;
    let lam = 0.5 * tr + (0.25 * tr * tr - det).max(0.0).sqrt();
    let (ux, uy) = if sxy.abs() > 1e-12 {
        let v = (lam - syy, sxy);
        let nv = v.0.hypot(v.1);
        (v.0 / nv, v.1 / nv)
    } else if sxx >= syy {
        (1.0, 0.0)
    } else {
        (0.0, 1.0)
    };
    let zs: Vec<f64> = pts.iter().map(|p| p.0).collect();
    let proj: Vec<f64> = pts.iter().map(|p| ux * p.1 + uy * p.2).collect();
    let q = Poly::fit(&zs, &proj, None, 2)
        .ok_or_else(|| CalibrateError::Failed("turning point fit".into()))?;
    let (c1, c2) = (q.coeffs[1], q.coeffs[2]);
    if c2.abs() < 1e-9 {
        return failed("the beads do not translate quadratically with z (no cubic phase mask?)");
    }
    let t = -c1 / (2.0 * c2);
    Ok((q.centre + q.scale * t, (ux, uy)))
}
