//! The scores an ideal estimator would reach: one that finds every true emitter and localises it with
//! unbiased Gaussian errors at the Cramér–Rao bound, under the matcher's gates. The benchmark a measured
//! [`score`](super::score) is compared with; [`ideal_scores_for_setup`] tabulates the biplane bound of a
//! setup for it.

use serde::Serialize;

use super::{ScoreError, ScoreParams};
use crate::instrument::crlb::{channels_for, compute, CrlbConfig, CrlbParams};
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

/// Most distinct backgrounds [`ideal_scores_for_setup`] tabulates the bound for.
pub const MAX_IDEAL_BACKGROUNDS: usize = 8;

/// The biplane bound of a setup tabulated over the photon counts, backgrounds and depths of a truth table:
/// photons log-spaced over the truth's range (7 values), each distinct background, depths every 250 nm.
struct BoundGrid {
    photon_grid: Vec<f64>,
    backgrounds: Vec<f64>,
    /// `tables[background][photons]`.
    tables: Vec<Vec<BoundTable>>,
}

impl BoundGrid {
    /// Computes the grid for `truth` (photons > 0, finite z, background ≥ 0 in every row).
    fn new(truth: &[TruthRow], setup: &Setup) -> Result<Self, ScoreError> {
        let fin = |v: f64| v.is_finite();
        let (mut nmin, mut nmax, mut zmin, mut zmax) =
            (f64::INFINITY, 0.0f64, f64::INFINITY, f64::NEG_INFINITY);
        let mut backgrounds: Vec<f64> = Vec::new();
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
            if !backgrounds
                .iter()
                .any(|b| (b - t.background).abs() <= 1e-9 * (1.0 + b))
            {
                backgrounds.push(t.background);
            }
        }
        if backgrounds.len() > MAX_IDEAL_BACKGROUNDS {
            return Err(ScoreError::TooManyBackgrounds {
                found: backgrounds.len(),
                max: MAX_IDEAL_BACKGROUNDS,
            });
        }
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
        // Read noise as extra Poisson-like background (the usual shifted-Poisson approximation).
        let read_var = setup.camera.read_noise_e * setup.camera.read_noise_e;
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
                        background: b + read_var,
                        z_min_nm: z0,
                        z_max_nm: z1,
                        z_step_nm: step,
                        roi_px: None,
                        nuisance: true,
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

    /// The bound [σx, σy, σz] (nm) at (photons, background, z), bilinear in (ln photons, z); `None` for a
    /// background not in the grid or where the bound is undefined.
    fn sigma(&self, photons: f64, background: f64, z: f64) -> Option<[f64; 3]> {
        let bi = self
            .backgrounds
            .iter()
            .position(|b| (b - background).abs() <= 1e-9 * (1.0 + b))?;
        let row = &self.tables[bi];
        if row.len() == 1 {
            return Self::at(&row[0], z);
        }
        let pg = &self.photon_grid;
        let ln = |v: f64| v.ln();
        let u = (ln(photons) - ln(pg[0])) / (ln(pg[1]) - ln(pg[0]));
        let j = (u.floor() as usize).min(row.len() - 2);
        let t = (u - j as f64).clamp(0.0, 1.0);
        let (a, b) = (Self::at(&row[j], z)?, Self::at(&row[j + 1], z)?);
        Some(std::array::from_fn(|k| a[k] + t * (b[k] - a[k])))
    }
}

/// [`IdealScores`] of `truth` for the biplane Cramér–Rao bound of `setup` (photons and backgrounds as
/// nuisance parameters; read noise enters as extra background, an EM excess factor is not modelled). The
/// bound is computed on a grid of photon counts (log-spaced over the truth's range), each distinct
/// background and depths every 250 nm over the truth's range, then interpolated bilinearly in
/// (ln photons, z).
///
/// # Errors
/// An empty truth table, a row with invalid photons / z / background, more than
/// [`MAX_IDEAL_BACKGROUNDS`] distinct backgrounds, invalid gates, or a failing bound computation.
pub fn ideal_scores_for_setup(
    truth: &[TruthRow],
    setup: &Setup,
    p: &ScoreParams,
) -> Result<IdealScores, ScoreError> {
    if truth.is_empty() {
        return Err(ScoreError::Empty("truth"));
    }
    let grid = BoundGrid::new(truth, setup)?;
    ideal_scores(truth, p, |n, b, z| grid.sigma(n, b, z))
}
