//! Construction of a spline PSF from a calibrated stack: gaps filled along z, every plane cleaned of noise
//! and pedestal, smoothing along z, and the separable natural-spline solves for the control coefficients.

use ndarray::Array2;

use super::{SplineError, SplinePsf, LANE_PAD};

impl SplinePsf {
    /// Build the interpolant through a stack (`planes[k]` at depth `z_nm[k]`, uniformly spaced, square or
    /// rectangular windows of one size, reference point `origin_px` (row, col)). Non-finite planes (no bead
    /// found at calibration) are filled by linear interpolation between the nearest finite planes.
    ///
    /// Every plane has unit sum (the shape only); [`SplinePsf::build_with_energy`] gives each plane the
    /// fraction of the emitter's light its window holds.
    ///
    /// # Errors
    /// Fewer than 4 planes, windows smaller than 4 px, planes of different sizes, uneven z spacing, no finite
    /// plane.
    pub fn build(
        planes: &[Array2<f32>],
        z_nm: &[f64],
        origin_px: (f64, f64),
        z_smooth_nm: f64,
    ) -> Result<Self, SplineError> {
        Self::build_with_energy(planes, z_nm, origin_px, z_smooth_nm, None)
    }

    /// As [`SplinePsf::build`], with plane `k` cleaned to a sum of `energy[k]` instead of 1: the fraction
    /// (0, 1] of an emitter's light that falls inside the window at that depth, so that the fitted photon
    /// count is the emitter's whole light rather than the light inside the window.
    ///
    /// # Errors
    /// As [`SplinePsf::build`]; an `energy` of another length than the planes, or a value outside (0, 1].
    pub fn build_with_energy(
        planes: &[Array2<f32>],
        z_nm: &[f64],
        origin_px: (f64, f64),
        z_smooth_nm: f64,
        energy: Option<&[f64]>,
    ) -> Result<Self, SplineError> {
        let nz = planes.len();
        if let Some(e) = energy {
            if e.len() != nz || e.iter().any(|v| !(v.is_finite() && *v > 0.0 && *v <= 1.0)) {
                return Err(SplineError::Input(format!(
                    "{} window energies for {nz} planes, each must be in (0, 1]",
                    e.len()
                )));
            }
        }
        if !(z_smooth_nm.is_finite() && z_smooth_nm >= 0.0) {
            return Err(SplineError::Input(format!(
                "z smoothing must be finite and ≥ 0 nm, got {z_smooth_nm}"
            )));
        }
        if nz < 4 || z_nm.len() != nz {
            return Err(SplineError::Input(format!(
                "need ≥ 4 planes with one depth each, got {nz} planes and {} depths",
                z_nm.len()
            )));
        }
        let (ny, nx) = planes[0].dim();
        if nx < 4 || ny < 4 {
            return Err(SplineError::Input(format!("{nx}×{ny} px window too small")));
        }
        if planes.iter().any(|p| p.dim() != (ny, nx)) {
            return Err(SplineError::Input("planes differ in size".into()));
        }
        let dz = (z_nm[nz - 1] - z_nm[0]) / (nz - 1) as f64;
        if !(dz.is_finite() && dz > 0.0)
            || z_nm
                .iter()
                .enumerate()
                .any(|(k, &z)| (z - z_nm[0] - k as f64 * dz).abs() > 1e-3 * dz)
        {
            return Err(SplineError::Input(
                "calibration depths must increase in equal steps".into(),
            ));
        }
        let finite: Vec<bool> = planes
            .iter()
            .map(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        if !finite.iter().any(|&f| f) {
            return Err(SplineError::Input("no finite PSF plane".into()));
        }
        // Samples f[k][r][c], gaps filled along z.
        let plane = nx * ny;
        let mut f = vec![0.0f64; nz * plane];
        for k in 0..nz {
            let src = if finite[k] {
                (k, k, 0.0)
            } else {
                let lo = (0..k).rev().find(|&j| finite[j]);
                let hi = (k + 1..nz).find(|&j| finite[j]);
                match (lo, hi) {
                    (Some(a), Some(b)) => (a, b, (k - a) as f64 / (b - a) as f64),
                    (Some(a), None) => (a, a, 0.0),
                    (None, Some(b)) => (b, b, 0.0),
                    (None, None) => unreachable!("a finite plane exists"),
                }
            };
            let (a, b, w) = src;
            for ((r, c), &va) in planes[a].indexed_iter() {
                let vb = planes[b][(r, c)];
                f[k * plane + r * nx + c] = (1.0 - w) * f64::from(va) + w * f64::from(vb);
            }
            clean_plane(&mut f[k * plane..(k + 1) * plane], nx, ny);
            if let Some(e) = energy {
                f[k * plane..(k + 1) * plane]
                    .iter_mut()
                    .for_each(|v| *v *= e[k]);
            }
        }
        smooth_along_z(&mut f, plane, nz, z_smooth_nm / dz);
        let (ex, ey, ez) = (nx + 2, ny + 2, nz + 2);
        let mut work = vec![0.0; nx.max(ny).max(nz)];
        // Along x: f (nz, ny, nx) → a (nz, ny, ex).
        let mut a = vec![0.0; nz * ny * ex];
        for k in 0..nz {
            for r in 0..ny {
                let i0 = (k * ny + r) * nx;
                let o0 = (k * ny + r) * ex;
                interpolate_line(&f[i0..i0 + nx], &mut a[o0..o0 + ex], &mut work);
            }
        }
        // Along y: a (nz, ny, ex) → b (nz, ey, ex).
        let mut b = vec![0.0; nz * ey * ex];
        let mut line = vec![0.0; ny.max(nz)];
        let mut outl = vec![0.0; ey.max(ez)];
        for k in 0..nz {
            for c in 0..ex {
                for r in 0..ny {
                    line[r] = a[(k * ny + r) * ex + c];
                }
                interpolate_line(&line[..ny], &mut outl[..ey], &mut work);
                for r in 0..ey {
                    b[(k * ey + r) * ex + c] = outl[r];
                }
            }
        }
        // Along z: b (nz, ey, ex) → coef (ez, ey, ex).
        let mut coef = vec![0.0f32; ez * ey * ex];
        let pe = ey * ex;
        for i in 0..pe {
            for k in 0..nz {
                line[k] = b[k * pe + i];
            }
            interpolate_line(&line[..nz], &mut outl[..ez], &mut work);
            for k in 0..ez {
                coef[k * pe + i] = outl[k] as f32;
            }
        }
        coef.resize(coef.len() + LANE_PAD, 0.0);
        Ok(Self {
            nx,
            ny,
            nz,
            z0_nm: z_nm[0],
            dz_nm: dz,
            origin_px,
            coef,
        })
    }
}

/// Control coefficients (length `n + 2`, with the natural end extension) of the interpolating cubic spline
/// through `f` (length `n ≥ 3`), written to `out`. `work` is scratch of length ≥ n.
pub(super) fn interpolate_line(f: &[f64], out: &mut [f64], work: &mut [f64]) {
    let n = f.len();
    // Natural ends give C₀ = f₀ and C_{n−1} = f_{n−1}; the interior solves C_{i−1} + 4C_i + C_{i+1} = 6f_i.
    let c = &mut out[1..n + 1];
    c[0] = f[0];
    c[n - 1] = f[n - 1];
    let m = n - 2;
    if m > 0 {
        // Thomas algorithm for the (1, 4, 1) system on unknowns 1..n−2: cp = modified super-diagonal,
        // c[i + 1] = modified right-hand side, then back substitution.
        let cp = &mut work[..m];
        let mut prev = 0.0;
        for i in 0..m {
            let mut r = 6.0 * f[i + 1];
            if i == 0 {
                r -= c[0];
            }
            if i == m - 1 {
                r -= c[n - 1];
            }
            let denom = if i == 0 { 4.0 } else { 4.0 - cp[i - 1] };
            cp[i] = 1.0 / denom;
            let rr = (r - if i == 0 { 0.0 } else { prev }) / denom;
            c[i + 1] = rr;
            prev = rr;
        }
        for i in (0..m - 1).rev() {
            c[i + 1] -= cp[i] * c[i + 2];
        }
    }
    out[0] = 2.0 * out[1] - out[2];
    out[n + 1] = 2.0 * out[n] - out[n - 1];
}

/// Gaussian smoothing (σ in planes, mirrored ends) of every pixel's profile along z of `f` (`nz` planes of
/// `plane` values): the planes of a calibrated stack carry independent noise, which an interpolating spline would
/// turn into a noisy ∂/∂z (inflating the apparent z information); the cubic-mask PSF changes slowly with z.
pub(super) fn smooth_along_z(f: &mut [f64], plane: usize, nz: usize, sigma: f64) {
    if sigma <= 0.0 || nz < 3 {
        return;
    }
    let half = ((3.0 * sigma).ceil() as usize).min(nz - 1);
    let w: Vec<f64> = (0..=half)
        .map(|d| (-0.5 * (d as f64 / sigma).powi(2)).exp())
        .collect();
    let mirror = |k: i64| -> usize {
        let n = nz as i64;
        let m = if k < 0 {
            -k
        } else if k >= n {
            2 * (n - 1) - k
        } else {
            k
        };
        m.clamp(0, n - 1) as usize
    };
    let mut line = vec![0.0; nz];
    for i in 0..plane {
        for k in 0..nz {
            let (mut s, mut ws) = (0.0, 0.0);
            for d in -(half as i64)..=(half as i64) {
                let wt = w[d.unsigned_abs() as usize];
                s += wt * f[mirror(k as i64 + d) * plane + i];
                ws += wt;
            }
            line[k] = s / ws;
        }
        for k in 0..nz {
            f[k * plane + i] = line[k];
        }
    }
}

/// Lateral Gaussian σ (px) of the blurred plane on which [`clean_plane`] finds the PSF's support.
pub(super) const SUPPORT_BLUR_PX: f64 = 1.5;
/// Support threshold of [`clean_plane`]: the blurred plane above this many σ of its noise.
pub(super) const SUPPORT_SIGMA: f64 = 3.0;
/// Dilation (px, square) of the thresholded support in [`clean_plane`].
pub(super) const SUPPORT_DILATE_PX: usize = 2;

/// Clean a background-subtracted PSF plane (`ny × nx`, row-major) of the calibration's noise and pedestal,
/// then scale it to unit sum. A plane averaged from a few beads carries their shot noise (≈ 1e-6 of the
/// unit sum per pixel at 10⁶ photons) over the whole window; left in the model it is structured model error
/// at high photon counts, and any rule that clips it (negative values set to 0, a low percentile taken as
/// pedestal) turns it into a positive pedestal that the fit pays for in photons (≈ 9 % over a 159² window).
/// So: the noise σ from the median absolute second difference along rows, centred on the dimmer half of the
/// plane blurred by a Gaussian of [`SUPPORT_BLUR_PX`]; the **support** = pixels where the blurred plane is
/// more than [`SUPPORT_SIGMA`] σ of the blurred noise above its median, dilated by [`SUPPORT_DILATE_PX`]; the
/// **pedestal** = the median outside that support (the far field's mean level: the calibration's background
/// estimate off, or a faint halo the background estimate of a frame cannot tell from background), subtracted;
/// the support found again, now above 0; pixels outside it set to 0, negative pixels inside it to 0 (a PSF is
/// non-negative). A noise-free plane (σ = 0) only has its negative pixels set to 0.
pub(super) fn clean_plane(p: &mut [f64], nx: usize, ny: usize) {
    if p.is_empty() || p.len() != nx * ny {
        return;
    }
    // Separable blur kernel and the blurred noise's σ factor (Σ w² of the 2D kernel = (Σ w_i²)²).
    let half = (3.0 * SUPPORT_BLUR_PX).ceil() as usize;
    let mut w: Vec<f64> = (0..=2 * half)
        .map(|i| {
            let x = i as f64 - half as f64;
            (-x * x / (2.0 * SUPPORT_BLUR_PX * SUPPORT_BLUR_PX)).exp()
        })
        .collect();
    let ws: f64 = w.iter().sum();
    w.iter_mut().for_each(|v| *v /= ws);
    let w2: f64 = w.iter().map(|v| v * v).sum();
    let mut tmp = vec![0.0; p.len()];
    let mut blur = vec![0.0; p.len()];
    blur_plane(p, nx, ny, &w, &mut tmp, &mut blur);
    let mut sorted = blur.clone();
    let m = sorted.len() / 2;
    let blur_median = *sorted.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1;
    // Noise σ: second differences along rows (variance 6 σ², zero on a linear ramp) centred on the dimmer
    // half of the blurred plane — the far field, where they hold noise only, even when the PSF fills much of
    // a small window.
    let mut d: Vec<f64> = Vec::with_capacity(p.len());
    for r in 0..ny {
        for c in 1..nx.saturating_sub(1) {
            let i = r * nx + c;
            if blur[i] <= blur_median {
                d.push((p[i - 1] - 2.0 * p[i] + p[i + 1]).abs());
            }
        }
    }
    let sigma = if d.is_empty() {
        0.0
    } else {
        let m = d.len() / 2;
        1.4826 * *d.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1 / 6f64.sqrt()
    };
    // Noise-free plane (σ = 0): nothing to separate, every pixel is support.
    let mut grown = vec![true; p.len()];
    if sigma.is_finite() && sigma > 0.0 {
        let threshold = SUPPORT_SIGMA * sigma * w2;
        let mut support = vec![false; p.len()];
        // Support where the blurred plane exceeds `level` by the threshold, dilated into `grown`.
        let mut mark = |blur: &[f64], level: f64, grown: &mut [bool]| {
            for (s, &b) in support.iter_mut().zip(blur) {
                *s = b - level > threshold;
            }
            dilate(&support, nx, ny, SUPPORT_DILATE_PX, grown);
        };
        // First relative to the blurred plane's median (most of a window is far field), so that a positive
        // pedestal does not make the whole window support.
        mark(&blur, blur_median, &mut grown);
        let mut outside: Vec<f64> = p
            .iter()
            .zip(&grown)
            .filter(|(_, &g)| !g)
            .map(|(&v, _)| v)
            .collect();
        // A pedestal needs a far field to be measured on (a fifth of the window).
        if outside.len() * 5 >= p.len() {
            let m = outside.len() / 2;
            let ped = *outside.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1;
            p.iter_mut().for_each(|v| *v -= ped);
            blur_plane(p, nx, ny, &w, &mut tmp, &mut blur);
            mark(&blur, 0.0, &mut grown);
        }
    }
    let mut sum = 0.0;
    for (v, &g) in p.iter_mut().zip(&grown) {
        *v = if g { v.max(0.0) } else { 0.0 };
        sum += *v;
    }
    if sum > 0.0 && sum.is_finite() {
        p.iter_mut().for_each(|v| *v /= sum);
    }
}

/// `out` = `p` (`ny × nx`) convolved with the separable kernel `w` (odd length) along x then y, edges clamped.
pub(super) fn blur_plane(
    p: &[f64],
    nx: usize,
    ny: usize,
    w: &[f64],
    tmp: &mut [f64],
    out: &mut [f64],
) {
    let half = (w.len() / 2) as i64;
    let clampi = |i: i64, n: usize| i.clamp(0, n as i64 - 1) as usize;
    for r in 0..ny {
        for c in 0..nx {
            tmp[r * nx + c] = w
                .iter()
                .enumerate()
                .map(|(k, &wk)| wk * p[r * nx + clampi(c as i64 + k as i64 - half, nx)])
                .sum();
        }
    }
    for r in 0..ny {
        for c in 0..nx {
            out[r * nx + c] = w
                .iter()
                .enumerate()
                .map(|(k, &wk)| wk * tmp[clampi(r as i64 + k as i64 - half, ny) * nx + c])
                .sum();
        }
    }
}

/// `out` = `m` (`ny × nx`) dilated by a `(2·rad + 1)²` square.
pub(super) fn dilate(m: &[bool], nx: usize, ny: usize, rad: usize, out: &mut [bool]) {
    for r in 0..ny {
        for c in 0..nx {
            let (r0, r1) = (r.saturating_sub(rad), (r + rad).min(ny - 1));
            let (c0, c1) = (c.saturating_sub(rad), (c + rad).min(nx - 1));
            out[r * nx + c] = (r0..=r1).any(|rr| m[rr * nx + c0..=rr * nx + c1].iter().any(|&b| b));
        }
    }
}
