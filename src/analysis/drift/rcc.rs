//! The bootstrap: redundant cross-correlation (RCC, Wang et al. 2014) of a few coarse time segments,
//! computed from point pairs instead of images.
//!
//! For two segments i < j, every pair (a ∈ i, b ∈ j) closer than `max_shift_nm` laterally votes for the
//! displacement `b − a` in a 2D histogram (bin ≈ the median lateral precision). Localisations of the same
//! emitters pile up at the segments' relative drift, unrelated pairs form a flat floor; a peak that does not
//! stand clear of the floor (3 √floor + 3 counts after smoothing, about 8 σ of the smoothed noise) is
//! rejected. The peak is refined by a mean shift over
//! the pairs near it, and the axial shift is the peak of the Δz histogram of those pairs. The drift of
//! every segment then follows from all pairwise shifts by least squares per axis (segment 0 fixed at 0),
//! dropping inconsistent pairs (residual beyond 3 robust σ) as long as every segment stays linked, and failing with [`DriftError::TooSparse`] if the
//! remaining pairs do not link all segments. At most [`MAX_POINTS`] points per segment vote, which bounds
//! the cost for dense data.

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::estimate::Cloud;
use super::grid::Grid;
use super::DriftError;

/// Largest number of localisations per coarse segment that vote.
const MAX_POINTS: usize = 5000;
/// Largest segment-index distance of a correlated pair (the redundancy).
const MAX_LAG: usize = 4;

/// Coarse drift: one node per segment at its centre frame.
pub(super) struct Coarse {
    /// Centre frame of each segment (0-based, fractional).
    pub centres: Vec<f64>,
    /// Drift of each segment x, y, z (nm), segment 0 = 0.
    pub nodes: [Vec<f64>; 3],
    /// Segment pairs correlated, and those kept in the solution.
    pub pairs: (usize, usize),
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let m = v.len() / 2;
    *v.select_nth_unstable_by(m, f64::total_cmp).1
}

/// Peak of a 1D or 2D histogram after a [1 2 1] smoothing: (index, smoothed value, mean of the smoothed
/// histogram).
fn smoothed_peak(h: &[f64], nx: usize, ny: usize) -> (usize, f64, f64) {
    let get = |x: isize, y: isize| {
        if x < 0 || y < 0 || x >= nx as isize || y >= ny as isize {
            0.0
        } else {
            h[y as usize * nx + x as usize]
        }
    };
    let wy: &[(isize, f64)] = if ny == 1 {
        &[(0, 1.0)]
    } else {
        &[(-1, 0.25), (0, 0.5), (1, 0.25)]
    };
    let (mut best, mut best_v, mut sum) = (0usize, f64::NEG_INFINITY, 0.0);
    for y in 0..ny as isize {
        for x in 0..nx as isize {
            let mut v = 0.0;
            for &(oy, w1) in wy {
                for (ox, w0) in [(-1isize, 0.25), (0, 0.5), (1, 0.25)] {
                    v += w0 * w1 * get(x + ox, y + oy);
                }
            }
            sum += v;
            if v > best_v {
                best_v = v;
                best = y as usize * nx + x as usize;
            }
        }
    }
    (best, best_v, sum / (nx * ny) as f64)
}

/// Mean shift of the 1-D values `v` from `c` with window half-width `r`.
fn mean_shift(v: &[f64], mut c: f64, r: f64) -> f64 {
    for _ in 0..8 {
        let (s, n) = v
            .iter()
            .filter(|x| (**x - c).abs() <= r)
            .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
        if n == 0 {
            break;
        }
        c = s / n as f64;
    }
    c
}

/// Relative drift of segment `j` with respect to segment `i` (nm), if the correlation peak is clear.
#[allow(clippy::too_many_arguments)]
fn pair_shift(
    pts: &[Vec<[f64; 3]>],
    grids: &[Grid],
    i: usize,
    j: usize,
    r: f64,
    bin: f64,
    bin_z: f64,
    sig: [f64; 2],
    use_z: bool,
) -> Option<[f64; 3]> {
    let nb = 2 * (r / bin).ceil() as usize + 1;
    let half = (nb / 2) as f64;
    let mut h = vec![0.0; nb * nb];
    for a in &pts[i] {
        grids[j].for_each_within(a, r, |_, b| {
            let ix = ((b[0] - a[0]) / bin + half + 0.5).floor();
            let iy = ((b[1] - a[1]) / bin + half + 0.5).floor();
            if ix >= 0.0 && iy >= 0.0 && (ix as usize) < nb && (iy as usize) < nb {
                h[iy as usize * nb + ix as usize] += 1.0;
            }
        });
    }
    let (best, peak, mean) = smoothed_peak(&h, nb, nb);
    if peak < mean + 3.0 * mean.sqrt() + 3.0 {
        return None;
    }
    let c0 = [
        ((best % nb) as f64 - half) * bin,
        ((best / nb) as f64 - half) * bin,
    ];
    // Pairs near the peak, for the mean shift and the axial histogram.
    let r_near = 3.0 * bin + 2.0 * sig[0];
    let mut near: Vec<[f64; 3]> = Vec::new();
    for a in &pts[i] {
        let q = [a[0] + c0[0], a[1] + c0[1], a[2]];
        grids[j].for_each_within(&q, r_near, |_, b| {
            near.push([b[0] - a[0], b[1] - a[1], b[2] - a[2]]);
        });
    }
    let r_ms = (2.0 * bin).max(2.0 * sig[0]);
    let mut c = c0;
    for _ in 0..8 {
        let (mut s, mut n) = ([0.0; 2], 0usize);
        for d in &near {
            if (d[0] - c[0]).powi(2) + (d[1] - c[1]).powi(2) <= r_ms * r_ms {
                s[0] += d[0];
                s[1] += d[1];
                n += 1;
            }
        }
        if n == 0 {
            return None;
        }
        c = [s[0] / n as f64, s[1] / n as f64];
    }
    let mut cz = 0.0;
    if use_z {
        let dz: Vec<f64> = near
            .iter()
            .filter(|d| (d[0] - c[0]).powi(2) + (d[1] - c[1]).powi(2) <= r_ms * r_ms)
            .map(|d| d[2])
            .collect();
        let nbz = 2 * (r / bin_z).ceil() as usize + 1;
        let hz_half = (nbz / 2) as f64;
        let mut hz = vec![0.0; nbz];
        for v in &dz {
            let k = (v / bin_z + hz_half + 0.5).floor();
            if k >= 0.0 && (k as usize) < nbz {
                hz[k as usize] += 1.0;
            }
        }
        let (bz, pz, _) = smoothed_peak(&hz, nbz, 1);
        if pz <= 0.0 {
            return None;
        }
        cz = mean_shift(
            &dz,
            (bz as f64 - hz_half) * bin_z,
            (2.0 * bin_z).max(2.0 * sig[1]),
        );
    }
    Some([c[0], c[1], cz])
}

/// Least-squares drift of `n` segments on one axis from pairwise shifts `d_j − d_i = s`, segment 0 fixed;
/// `None` if the pairs do not link every segment.
fn solve(n: usize, pairs: &[(usize, usize, f64)]) -> Option<Vec<f64>> {
    let m = n - 1;
    let mut a = DMatrix::<f64>::zeros(m, m);
    let mut rhs = DVector::zeros(m);
    for &(i, j, s) in pairs {
        // Row of the design matrix: +1 at j, −1 at i (index shifted by the fixed segment 0).
        let coef = [(i, -1.0), (j, 1.0)];
        for &(p, cp) in &coef {
            if p == 0 {
                continue;
            }
            for &(q, cq) in &coef {
                if q != 0 {
                    a[(p - 1, q - 1)] += cp * cq;
                }
            }
            rhs[p - 1] += cp * s;
        }
    }
    let x = a.cholesky()?.solve(&rhs);
    let mut out = vec![0.0; n];
    out[1..].copy_from_slice(x.as_slice());
    Some(out)
}

/// [`solve`] with up to three rounds of dropping pairs whose residual exceeds `max(3 robust σ, floor)`;
/// a round that would unlink a segment is not applied.
fn solve_robust(n: usize, mut pairs: Vec<(usize, usize, f64)>, floor: f64) -> Option<Vec<f64>> {
    let mut nodes = solve(n, &pairs)?;
    for _ in 0..3 {
        let res: Vec<f64> = pairs
            .iter()
            .map(|&(i, j, s)| s - (nodes[j] - nodes[i]))
            .collect();
        let mut abs: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        let limit = (3.0 * 1.4826 * median(&mut abs)).max(floor);
        let kept: Vec<(usize, usize, f64)> = pairs
            .iter()
            .zip(&res)
            .filter(|(_, r)| r.abs() <= limit)
            .map(|(p, _)| *p)
            .collect();
        if kept.len() == pairs.len() {
            break;
        }
        match solve(n, &kept) {
            Some(x) => {
                nodes = x;
                pairs = kept;
            }
            None => break,
        }
    }
    Some(nodes)
}

/// Coarse drift of `n_seg` segments by redundant cross-correlation (module docs).
pub(super) fn rcc(cloud: &Cloud, n_seg: usize, max_shift_nm: f64) -> Result<Coarse, DriftError> {
    let ranges = cloud.seg_ranges(cloud.n_frames.div_ceil(n_seg));
    let n_seg = ranges.len();
    if n_seg < 2 {
        return Err(DriftError::TooSparse("fewer than two time segments".into()));
    }
    let sig = cloud.median_sigma();
    let bin = sig[0].clamp(5.0, 20.0);
    let bin_z = (sig[1] / 2.0).clamp(10.0, 50.0);
    let pts: Vec<Vec<[f64; 3]>> = ranges
        .iter()
        .map(|&(a, b)| {
            let stride = (b - a).div_ceil(MAX_POINTS).max(1);
            (a..b).step_by(stride).map(|i| cloud.pos[i]).collect()
        })
        .collect();
    let grids: Vec<Grid> = pts
        .iter()
        .map(|p| Grid::new(p, 0..p.len() as u32, max_shift_nm, false))
        .collect();
    let lag = if n_seg <= MAX_LAG + 1 { n_seg } else { MAX_LAG };
    let candidates: Vec<(usize, usize)> = (0..n_seg)
        .flat_map(|i| ((i + 1)..n_seg.min(i + lag + 1)).map(move |j| (i, j)))
        .collect();
    let pairs: Vec<(usize, usize, [f64; 3])> = candidates
        .par_iter()
        .filter_map(|&(i, j)| {
            pair_shift(
                &pts,
                &grids,
                i,
                j,
                max_shift_nm,
                bin,
                bin_z,
                sig,
                cloud.use_z,
            )
            .map(|s| (i, j, s))
        })
        .collect();
    let n_candidates = candidates.len();
    if 2 * pairs.len() < n_candidates {
        return Err(DriftError::TooSparse(format!(
            "only {} of {} coarse segment pairs show a clear cross-correlation peak (too few repeated \
             localisations of the same emitters)",
            pairs.len(),
            n_candidates
        )));
    }
    let unlinked = || {
        DriftError::TooSparse(
            "the cross-correlation of the coarse segments does not link every segment".into(),
        )
    };
    let kept = pairs.len();
    let axis = |ax: usize, floor: f64| {
        solve_robust(
            n_seg,
            pairs.iter().map(|&(i, j, s)| (i, j, s[ax])).collect(),
            floor,
        )
        .ok_or_else(unlinked)
    };
    let mut nodes = [
        axis(0, 2.0 * bin)?,
        axis(1, 2.0 * bin)?,
        axis(2, 2.0 * bin_z)?,
    ];
    let centres = ranges
        .iter()
        .map(|&(a, b)| {
            if b > a {
                (f64::from(cloud.frame[a]) + f64::from(cloud.frame[b - 1])) / 2.0
            } else {
                f64::NAN
            }
        })
        .collect();
    if !cloud.use_z {
        nodes[2].iter_mut().for_each(|v| *v = 0.0);
    }
    Ok(Coarse {
        centres,
        nodes,
        pairs: (n_candidates, kept),
    })
}
