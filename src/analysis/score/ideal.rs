//! The scores an ideal estimator would reach: one that finds every true emitter and localises it with
//! unbiased Gaussian errors at the Cramér–Rao bound, under the matcher's gates. The benchmark a measured
//! [`score`](super::score) is compared with; [`ideal_scores_for_setup`] tabulates the biplane bound of a
//! setup for it.

use serde::Serialize;

use super::{ScoreError, ScoreParams};
use crate::instrument::crlb::{channels_for, compute, CrlbConfig, CrlbParams, PixelNoise};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::pupil_from_setup;
use crate::io::table::TruthRow;

/// Expected scores of an ideal estimator that finds every true emitter and localises it with unbiased
/// Gaussian errors at the Cramér–Rao bound (what "CRLB-efficient and finds all" can reach under the gates).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IdealScores {
    /// Expected Jaccard index (%): `E[TP] / (N + E[FP])` with `E[FP] = N − E[TP]` (a localisation outside
    /// the gates is both a false positive and a miss).
    pub jaccard: f64,
    /// Expected recall = precision (%).
    pub recall: f64,
    /// Emitters whose bound was available (the others count as misses).
    pub n_with_bound: usize,
    /// Number of true emitters.
    pub n_truth: usize,
}

/// Probability that an estimate with independent Gaussian errors `σ = (σx, σy, σz)` (nm) falls inside the
/// lateral gate `r` (disk) and the axial gate `g` (|Δz| ≤ g). The lateral part uses the Rayleigh law with
/// `σ̄² = (σx² + σy²)/2` (exact when σx = σy).
pub fn gate_probability(sigma: [f64; 3], max_lateral_nm: f64, max_axial_nm: Option<f64>) -> f64 {
    let s2 = 0.5 * (sigma[0] * sigma[0] + sigma[1] * sigma[1]);
    let lateral = 1.0 - (-max_lateral_nm * max_lateral_nm / (2.0 * s2)).exp();
    let axial = max_axial_nm.map_or(1.0, |g| {
        libm::erf(g / (sigma[2] * std::f64::consts::SQRT_2))
    });
    lateral * axial
}

/// [`IdealScores`] of `truth` for the bound `bound(photons, background, z_nm) → Some([σx, σy, σz])` (nm) under
/// the gates of `p` (pairing is assumed unambiguous: the emitters are sparse).
///
/// # Errors
/// Invalid gates; an empty truth table.
pub fn ideal_scores(
    truth: &[TruthRow],
    p: &ScoreParams,
    mut bound: impl FnMut(f64, f64, f64) -> Option<[f64; 3]>,
) -> Result<IdealScores, ScoreError> {
    p.validate()?;
    if truth.is_empty() {
        return Err(ScoreError::Empty("truth"));
    }
    let (mut tp, mut n_with) = (0.0, 0usize);
    for t in truth {
        if let Some(s) = bound(t.photons, t.background, t.z_nm) {
            if s.iter().all(|v| v.is_finite() && *v > 0.0) {
                tp += gate_probability(s, p.max_lateral_nm, p.max_axial_nm);
                n_with += 1;
            }
        }
    }
    let n = truth.len() as f64;
    Ok(IdealScores {
        jaccard: 100.0 * tp / (n + (n - tp)),
        recall: 100.0 * tp / n,
        n_with_bound: n_with,
        n_truth: truth.len(),
    })
}

/// The bound on a depth grid: (z in nm, [σx, σy, σz] in nm where the Fisher matrix is regular).
type BoundTable = (Vec<f64>, Vec<Option<[f64; 3]>>);

/// Most background levels [`ideal_scores_for_setup`] tabulates the bound at. A truth with at most this many
/// distinct backgrounds is tabulated at each of them (exact in the background); with more, the bound is
/// tabulated at this many levels over the truth's range and interpolated between them
/// (`background_levels`).
pub const MAX_IDEAL_BACKGROUNDS: usize = 8;

/// Background levels (photons per pixel, per channel; ascending) to tabulate the bound of `backgrounds` at:
/// the distinct values when there are at most `max_levels` of them, else `max_levels` (≥ 2) levels from the
/// smallest to the largest, evenly spaced in `√(b + added_var_e2)` (`added_var_e2`: the camera's variance
/// `σ_r² + q²/12`). The bound's variance is close to linear in the pixel variance `b + σ²` (Thompson et al.
/// 2002) and bends like a square root only where `b + σ²` is small (Mortensen et al. 2010), so this spacing
/// puts the levels where the interpolation needs them.
fn background_levels(backgrounds: &[f64], max_levels: usize, added_var_e2: f64) -> Vec<f64> {
    let mut distinct: Vec<f64> = Vec::new();
    for &b in backgrounds {
        if !distinct.iter().any(|d| same_background(*d, b)) {
            distinct.push(b);
        }
    }
    distinct.sort_by(f64::total_cmp);
    let max_levels = max_levels.max(2);
    if distinct.len() <= max_levels {
        return distinct;
    }
    let (lo, hi) = (distinct[0], distinct[distinct.len() - 1]);
    let v = added_var_e2.max(0.0);
    let (u0, u1) = ((lo + v).sqrt(), (hi + v).sqrt());
    let mut levels: Vec<f64> = (0..max_levels)
        .map(|i| {
            let u = u0 + (u1 - u0) * i as f64 / (max_levels - 1) as f64;
            (u * u - v).clamp(lo, hi)
        })
        .collect();
    levels[0] = lo;
    levels[max_levels - 1] = hi;
    levels
}

/// Whether two backgrounds are the same level (relative tolerance 1e-9).
fn same_background(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + a.abs())
}

/// The biplane bound of a setup tabulated over the photon counts, backgrounds and depths of a truth table:
/// photons log-spaced over the truth's range (7 values), background levels from [`background_levels`],
/// depths every 250 nm.
struct BoundGrid {
    photon_grid: Vec<f64>,
    /// Ascending.
    backgrounds: Vec<f64>,
    /// `tables[background][photons]`.
    tables: Vec<Vec<BoundTable>>,
}

impl BoundGrid {
    /// Computes the grid for `truth` (photons > 0, finite z, background ≥ 0 in every row) with at most
    /// `max_levels` background levels.
    fn new(truth: &[TruthRow], setup: &Setup, max_levels: usize) -> Result<Self, ScoreError> {
        let fin = |v: f64| v.is_finite();
        let (mut nmin, mut nmax, mut zmin, mut zmax) =
            (f64::INFINITY, 0.0f64, f64::INFINITY, f64::NEG_INFINITY);
        for t in truth {
            if !(fin(t.photons)
                && t.photons > 0.0
                && fin(t.z_nm)
                && fin(t.background)
                && t.background >= 0.0)
            {
                return Err(ScoreError::InvalidTruth(format!("{t:?}")));
            }
            nmin = nmin.min(t.photons);
            nmax = nmax.max(t.photons);
            zmin = zmin.min(t.z_nm);
            zmax = zmax.max(t.z_nm);
        }
        let noise = PixelNoise::from_camera(&setup.camera);
        let bgs: Vec<f64> = truth.iter().map(|t| t.background).collect();
        let backgrounds = background_levels(&bgs, max_levels, noise.added_variance_e2());
        let photon_grid: Vec<f64> = if nmax / nmin < 1.0001 {
            vec![nmin]
        } else {
            (0..7)
                .map(|i| nmin * (nmax / nmin).powf(f64::from(i) / 6.0))
                .collect()
        };
        let step = 250.0;
        let z0 = (zmin / step).floor() * step;
        let z1 = ((zmax / step).ceil() * step).max(z0 + step);
        let base = pupil_from_setup(setup);
        let offsets = [
            setup.channels[0].focus_offset_nm,
            setup.channels[1].focus_offset_nm,
        ];
        let channels = channels_for(CrlbConfig::Biplane, &base, offsets);
        let mut tables: Vec<Vec<BoundTable>> = Vec::new();
        for &b in &backgrounds {
            let mut row = Vec::new();
            for &n in &photon_grid {
                let r = compute(
                    "biplane",
                    &channels,
                    &CrlbParams {
                        pixel_nm: setup.pixel_size_nm,
                        photons: n,
                        background: b,
                        z_min_nm: z0,
                        z_max_nm: z1,
                        z_step_nm: step,
                        roi_px: None,
                        nuisance: true,
                        noise,
                    },
                )?;
                let s: Vec<Option<[f64; 3]>> = (0..r.z_nm.len())
                    .map(
                        |i| match (r.sigma_x_nm[i], r.sigma_y_nm[i], r.sigma_z_nm[i]) {
                            (Some(x), Some(y), Some(z)) => Some([x, y, z]),
                            _ => None,
                        },
                    )
                    .collect();
                row.push((r.z_nm, s));
            }
            tables.push(row);
        }
        Ok(Self {
            photon_grid,
            backgrounds,
            tables,
        })
    }

    /// The bound [σx, σy, σz] (nm) of one table at depth `z` (nm), linear in z.
    fn at(tab: &BoundTable, z: f64) -> Option<[f64; 3]> {
        let (zs, s) = tab;
        let i = zs
            .partition_point(|&v| v <= z)
            .clamp(1, zs.len().max(2) - 1);
        if zs.len() < 2 {
            return s.first().copied().flatten();
        }
        let t = ((z - zs[i - 1]) / (zs[i] - zs[i - 1])).clamp(0.0, 1.0);
        let (a, b) = (s[i - 1]?, s[i]?);
        Some(std::array::from_fn(|k| a[k] + t * (b[k] - a[k])))
    }

    /// The bound [σx, σy, σz] (nm) of background level `bi` at (photons, z), bilinear in (ln photons, z).
    fn at_level(&self, bi: usize, photons: f64, z: f64) -> Option<[f64; 3]> {
        let row = &self.tables[bi];
        if row.len() == 1 {
            return Self::at(&row[0], z);
        }
        let pg = &self.photon_grid;
        let ln = |v: f64| v.ln();
        let u = (ln(photons) - ln(pg[0])) / (ln(pg[1]) - ln(pg[0]));
        let j = (u.floor().max(0.0) as usize).min(row.len() - 2);
        let t = (u - j as f64).clamp(0.0, 1.0);
        let (a, b) = (Self::at(&row[j], z)?, Self::at(&row[j + 1], z)?);
        Some(std::array::from_fn(|k| a[k] + t * (b[k] - a[k])))
    }

    /// The bound [σx, σy, σz] (nm) at (photons, background, z): at a tabulated background level bilinear in
    /// (ln photons, z), between two levels with the variance σ² linear in the background; `None` outside the
    /// levels' range or where the bound is undefined.
    fn sigma(&self, photons: f64, background: f64, z: f64) -> Option<[f64; 3]> {
        let lv = &self.backgrounds;
        if let Some(bi) = lv.iter().position(|&b| same_background(b, background)) {
            return self.at_level(bi, photons, z);
        }
        let hi = lv.partition_point(|&b| b < background);
        if hi == 0 || hi == lv.len() {
            return None;
        }
        let t = (background - lv[hi - 1]) / (lv[hi] - lv[hi - 1]);
        let (a, b) = (
            self.at_level(hi - 1, photons, z)?,
            self.at_level(hi, photons, z)?,
        );
        Some(std::array::from_fn(|k| {
            (a[k] * a[k] + t * (b[k] * b[k] - a[k] * a[k])).sqrt()
        }))
    }
}

/// [`IdealScores`] of `truth` for the biplane Cramér–Rao bound of `setup` (photons and backgrounds as
/// nuisance parameters; the camera's read noise, ADU rounding and EM excess noise as in
/// [`PixelNoise::from_camera`]). The bound is computed on a grid of photon counts (log-spaced over the
/// truth's range), background levels (the distinct backgrounds, or [`MAX_IDEAL_BACKGROUNDS`] levels over
/// their range when there are more, see `background_levels`) and depths every 250 nm over the truth's
/// range, then interpolated in (ln photons, background, z). The bound varies smoothly with the background
/// (through the pixel variance `b + σ_r² + q²/12`), so the interpolation moves the ideal Jaccard by a small
/// fraction of a point (a test compares it with the bound at every emitter's own background).
///
/// # Errors
/// An empty truth table, a row with invalid photons / z / background, invalid gates, or a failing bound
/// computation.
pub fn ideal_scores_for_setup(
    truth: &[TruthRow],
    setup: &Setup,
    p: &ScoreParams,
) -> Result<IdealScores, ScoreError> {
    ideal_scores_with_levels(truth, setup, p, MAX_IDEAL_BACKGROUNDS)
}

/// [`ideal_scores_for_setup`] with at most `max_levels` background levels in the grid.
fn ideal_scores_with_levels(
    truth: &[TruthRow],
    setup: &Setup,
    p: &ScoreParams,
    max_levels: usize,
) -> Result<IdealScores, ScoreError> {
    if truth.is_empty() {
        return Err(ScoreError::Empty("truth"));
    }
    p.validate()?;
    let grid = BoundGrid::new(truth, setup, max_levels)?;
    ideal_scores(truth, p, |n, b, z| grid.sigma(n, b, z))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn background_levels_are_exact_up_to_the_limit_then_spread() {
        let b = [5.0, 2.0, 5.0 + 1e-12, 3.0];
        assert_eq!(background_levels(&b, 8, 2.25), vec![2.0, 3.0, 5.0]);
        let many: Vec<f64> = (0..95).map(|i| 2.0 + 8.0 * f64::from(i) / 94.0).collect();
        let lv = background_levels(&many, 8, 2.25);
        assert_eq!(lv.len(), 8);
        assert_eq!((lv[0], lv[7]), (2.0, 10.0));
        // Even in √(b + σ²), hence closer together at low background.
        let u: Vec<f64> = lv.iter().map(|b| (b + 2.25).sqrt()).collect();
        let du = (u[7] - u[0]) / 7.0;
        assert!(u.windows(2).all(|w| (w[1] - w[0] - du).abs() < 1e-12));
        assert!(lv[1] - lv[0] < lv[7] - lv[6]);
    }

    /// The interpolated grid against the bound computed at each emitter's own photons, background and depth
    /// (no grid at all): a truth with 12 distinct backgrounds over 0.3 … 10 e⁻/px (no read noise, where
    /// the bound bends most near b = 0), gates tight enough that every emitter's gate probability is
    /// between 0.1 and 0.99, so the Jaccard is sensitive to the bound.
    #[test]
    fn interpolated_backgrounds_move_the_ideal_jaccard_by_less_than_a_point() {
        let mut setup = Setup::demo();
        setup.camera.read_noise_e = 0.0;
        let truth: Vec<TruthRow> = (0..12u32)
            .map(|i| {
                let f = f64::from(i) / 11.0;
                TruthRow {
                    frame: i,
                    x_nm: 5000.0,
                    y_nm: 5000.0,
                    z_nm: -1100.0 + 2100.0 * f,
                    photons: 2000.0,
                    background: 0.3 + 9.7 * f * f,
                }
            })
            .collect();
        let p = ScoreParams {
            max_lateral_nm: 25.0,
            max_axial_nm: Some(250.0),
            ..ScoreParams::default()
        };
        let channels = channels_for(
            CrlbConfig::Biplane,
            &pupil_from_setup(&setup),
            [
                setup.channels[0].focus_offset_nm,
                setup.channels[1].focus_offset_nm,
            ],
        );
        let exact_bound = |n: f64, b: f64, z: f64| -> Option<[f64; 3]> {
            let r = compute(
                "biplane",
                &channels,
                &CrlbParams {
                    pixel_nm: setup.pixel_size_nm,
                    photons: n,
                    background: b,
                    z_min_nm: z,
                    z_max_nm: z,
                    z_step_nm: 1.0,
                    roi_px: None,
                    nuisance: true,
                    noise: PixelNoise::from_camera(&setup.camera),
                },
            )
            .ok()?;
            Some([r.sigma_x_nm[0]?, r.sigma_y_nm[0]?, r.sigma_z_nm[0]?])
        };
        let mut probs = Vec::new();
        let exact = ideal_scores(&truth, &p, |n, b, z| {
            let s = exact_bound(n, b, z)?;
            probs.push((gate_probability(s, p.max_lateral_nm, p.max_axial_nm), s));
            Some(s)
        })
        .unwrap();
        assert!(
            probs.iter().all(|&(q, _)| (0.1..0.99).contains(&q)),
            "gate probabilities {probs:?}"
        );
        let binned = ideal_scores_for_setup(&truth, &setup, &p).unwrap();
        assert_eq!(binned.n_with_bound, truth.len());
        assert!(
            (binned.jaccard - exact.jaccard).abs() < 1.0,
            "interpolated {} vs exact {}",
            binned.jaccard,
            exact.jaccard
        );
        // Per emitter, the interpolated bound is within 1 % of the exact one.
        let grid = BoundGrid::new(&truth, &setup, MAX_IDEAL_BACKGROUNDS).unwrap();
        assert_eq!(grid.backgrounds.len(), MAX_IDEAL_BACKGROUNDS);
        for t in &truth {
            let (g, e) = (
                grid.sigma(t.photons, t.background, t.z_nm).unwrap(),
                exact_bound(t.photons, t.background, t.z_nm).unwrap(),
            );
            for k in 0..3 {
                assert!((g[k] / e[k] - 1.0).abs() < 0.01, "{t:?}: {g:?} vs {e:?}");
            }
        }
    }
}
