//! Precision from repeated acquisitions, [`repeat_precision`]: two acquisitions A and B of the same beads are
//! localised; a bead's two localisations are paired when each is the other's nearest neighbour in 3D and
//! they are at most `max_distance_nm` apart (in the same frame by default, so z-stacks recorded twice pair
//! frame by frame). The differences ε = A − B are binned by the pair's mean z (bins of `z_bin_nm`, centred on
//! `z_bin_origin_nm + k·z_bin_nm`) and in each bin, per axis p ∈ {x, y, z},
//!
//! σ_p = √( Σᵢ (ε_p,i − ε̄_p)² / (2(n − 1)) )      (thesis Eq. 4.8)
//!
//! the √2 in the denominator accounting for the difference of two equally precise localisations. Normality of
//! ε is checked with a one-sample Kolmogorov–Smirnov test ([`ks_test_normal`]) of the standardised
//! differences (ε − ε̄)/s against N(0, 1), s the sample standard deviation; since mean and spread are
//! estimated from the same data (Lilliefors' setting) the p-values are conservative (too large), as in the
//! thesis' use. One table holding both repeats (frames 2k and 2k+1 are repeats of each other) is handled by
//! [`repeat_precision_alternate_frames`].

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::grid::Grid;
use super::{ks_test_normal, positive_finite, KsTest, ScoreError};
use crate::io::table::Localization;

/// Which localisations of A and B may be paired.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum FramePairing {
    /// Only localisations with the same frame number (repeats of a z-stack, frame by frame).
    SameFrame,
    /// Any frame (A and B each one snapshot, or frames not corresponding).
    AnyFrame,
}

/// Parameters of [`repeat_precision`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PrecisionParams {
    /// Largest 3D distance (nm) between the two localisations of one bead. Default 1000.
    pub max_distance_nm: f64,
    /// Width of the z bins (nm). Default 1000.
    pub z_bin_nm: f64,
    /// Centre of one z bin (nm); bins are centred on `z_bin_origin_nm + k·z_bin_nm`. Default 0.
    pub z_bin_origin_nm: f64,
    /// Which localisations may pair. Default [`FramePairing::SameFrame`].
    pub frames: FramePairing,
    /// Bins with fewer pairs are left out of the report (≥ 2). Default 3.
    pub min_pairs_per_bin: usize,
}

impl Default for PrecisionParams {
    fn default() -> Self {
        Self {
            max_distance_nm: 1000.0,
            z_bin_nm: 1000.0,
            z_bin_origin_nm: 0.0,
            frames: FramePairing::SameFrame,
            min_pairs_per_bin: 3,
        }
    }
}

impl PrecisionParams {
    /// Checks the distances are finite and positive and `min_pairs_per_bin ≥ 2`.
    pub fn validate(&self) -> Result<(), ScoreError> {
        positive_finite("max_distance_nm", self.max_distance_nm)?;
        positive_finite("z_bin_nm", self.z_bin_nm)?;
        if !self.z_bin_origin_nm.is_finite() {
            return Err(ScoreError::InvalidParameter {
                name: "z_bin_origin_nm",
                value: self.z_bin_origin_nm,
                reason: "must be finite",
            });
        }
        if self.min_pairs_per_bin < 2 {
            return Err(ScoreError::InvalidParameter {
                name: "min_pairs_per_bin",
                value: self.min_pairs_per_bin as f64,
                reason: "must be at least 2",
            });
        }
        Ok(())
    }
}

/// Precision in one z bin (nm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrecisionBin {
    /// Bin centre (nm).
    pub z_center_nm: f64,
    /// Lower bin edge (nm, inclusive).
    pub z_min_nm: f64,
    /// Upper bin edge (nm, exclusive).
    pub z_max_nm: f64,
    /// Number of pairs in the bin.
    pub n: usize,
    /// σx by Eq. 4.8 (nm).
    pub sigma_x_nm: f64,
    /// σy by Eq. 4.8 (nm).
    pub sigma_y_nm: f64,
    /// σz by Eq. 4.8 (nm).
    pub sigma_z_nm: f64,
    /// Mean x difference A − B (nm): drift between the acquisitions.
    pub mean_diff_x_nm: f64,
    /// Mean y difference A − B (nm).
    pub mean_diff_y_nm: f64,
    /// Mean z difference A − B (nm).
    pub mean_diff_z_nm: f64,
    /// KS normality test of the standardised x differences.
    pub ks_x: KsTest,
    /// KS normality test of the standardised y differences.
    pub ks_y: KsTest,
    /// KS normality test of the standardised z differences.
    pub ks_z: KsTest,
    /// Root-mean-square reported uncertainty in x of the bin's localisations (nm); NaN if not reported.
    pub uncertainty_x_nm: f64,
    /// Root-mean-square reported uncertainty in y (nm).
    pub uncertainty_y_nm: f64,
    /// Root-mean-square reported uncertainty in z (nm).
    pub uncertainty_z_nm: f64,
    /// Standard deviation of the x difference divided by its reported uncertainty `√(u_A² + u_B²)`
    /// (1 = calibrated uncertainties); NaN if uncertainties are missing.
    pub error_ratio_x: f64,
    /// The same for y.
    pub error_ratio_y: f64,
    /// The same for z.
    pub error_ratio_z: f64,
}

/// Indices of the two localisations of one bead (into A and B, or both into the single table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RepeatPair {
    /// Index of the localisation in A.
    pub a: usize,
    /// Index of the localisation in B.
    pub b: usize,
}

/// Result of [`repeat_precision`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrecisionReport {
    /// Bins with at least `min_pairs_per_bin` pairs, by increasing z.
    pub bins: Vec<PrecisionBin>,
    /// Localisations in A.
    pub n_a: usize,
    /// Localisations in B.
    pub n_b: usize,
    /// Mutual-nearest-neighbour pairs found (including those in bins left out).
    pub n_pairs: usize,
    /// Unweighted mean of the bins' σx (nm); NaN without bins.
    pub mean_sigma_x_nm: f64,
    /// Unweighted mean of the bins' σy (nm).
    pub mean_sigma_y_nm: f64,
    /// Unweighted mean of the bins' σz (nm).
    pub mean_sigma_z_nm: f64,
    /// Over all binned pairs: standard deviation of (x_A − x_B) / √(u_A² + u_B²) with the reported
    /// uncertainties u (1 = calibrated); NaN if uncertainties are missing.
    pub error_ratio_x: f64,
    /// The same for y.
    pub error_ratio_y: f64,
    /// The same for z.
    pub error_ratio_z: f64,
    /// The parameters used.
    pub params: PrecisionParams,
    /// All pairs, sorted by A index (not serialised).
    #[serde(skip_serializing)]
    pub pairs: Vec<RepeatPair>,
}

/// A localisation reduced to what pairing needs.
#[derive(Clone, Copy)]
struct Point {
    index: usize,
    frame: u32,
    p: [f64; 3],
    /// Reported uncertainties (nm; NaN if absent).
    u: [f64; 3],
}

fn points<'a>(
    locs: impl Iterator<Item = (usize, &'a Localization)>,
    frame: impl Fn(u32) -> u32,
) -> Vec<Point> {
    locs.filter(|(_, l)| l.x_nm.is_finite() && l.y_nm.is_finite() && l.z_nm.is_finite())
        .map(|(index, l)| Point {
            index,
            frame: frame(l.frame),
            p: [l.x_nm, l.y_nm, l.z_nm],
            u: [l.uncertainty_x_nm, l.uncertainty_y_nm, l.uncertainty_z_nm],
        })
        .collect()
}

/// For each point of `from`, the nearest point of `to` within `r` (3D), by index into `to`.
fn nearest_within(from: &[Point], to: &[Point], r: f64, same_frame: bool) -> Vec<Option<usize>> {
    let key = |p: &Point| if same_frame { p.frame } else { 0 };
    let grid = Grid::new(
        r,
        to.iter()
            .enumerate()
            .map(|(k, p)| (k, key(p), p.p[0], p.p[1])),
    );
    from.iter()
        .map(|q| {
            let mut best = None;
            let mut best_d2 = r * r;
            grid.near(key(q), q.p[0], q.p[1], |k| {
                let d2: f64 = (0..3).map(|a| (to[k].p[a] - q.p[a]).powi(2)).sum();
                if d2 < best_d2 || (d2 == best_d2 && best.is_none()) {
                    best_d2 = d2;
                    best = Some(k);
                }
            });
            best
        })
        .collect()
}

/// σ (Eq. 4.8), mean and KS test of one axis of a bin's differences; `buf` is scratch.
fn axis_stats(eps: impl Iterator<Item = f64> + Clone, buf: &mut Vec<f64>) -> (f64, f64, KsTest) {
    buf.clear();
    buf.extend(eps);
    let n = buf.len() as f64;
    let mean = buf.iter().sum::<f64>() / n;
    let ss: f64 = buf.iter().map(|e| (e - mean).powi(2)).sum();
    let sigma = (ss / (2.0 * (n - 1.0))).sqrt();
    let s = (ss / (n - 1.0)).sqrt();
    let ks = if s > 0.0 && s.is_finite() {
        for e in buf.iter_mut() {
            *e = (*e - mean) / s;
        }
        ks_test_normal(buf)
    } else {
        KsTest {
            n: buf.len(),
            ..KsTest::UNDEFINED
        }
    };
    (sigma, mean, ks)
}

/// Standard deviation of `(A − B) / √(u_A² + u_B²)` on one axis, after removing the mean difference; NaN if
/// fewer than 2 pairs or any uncertainty is missing or not positive.
fn error_ratio_std<'a>(pairs: impl Iterator<Item = (&'a Point, &'a Point)>, axis: usize) -> f64 {
    let mut v = Vec::new();
    for (pa, pb) in pairs {
        let s2 = pa.u[axis].powi(2) + pb.u[axis].powi(2);
        if !(s2.is_finite() && s2 > 0.0) {
            return f64::NAN;
        }
        v.push((pa.p[axis] - pb.p[axis]) / s2.sqrt());
    }
    if v.len() < 2 {
        return f64::NAN;
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (v.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

fn precision_core(
    a: &[Point],
    b: &[Point],
    n_a: usize,
    n_b: usize,
    params: &PrecisionParams,
) -> PrecisionReport {
    let same_frame = params.frames == FramePairing::SameFrame;
    let r = params.max_distance_nm;
    let nn_a = nearest_within(a, b, r, same_frame);
    let nn_b = nearest_within(b, a, r, same_frame);
    // Mutual pairs: (bin, A point, B point).
    let w = params.z_bin_nm;
    let mut pairs: Vec<(i64, usize, usize)> = nn_a
        .iter()
        .enumerate()
        .filter_map(|(i, nb)| {
            let j = (*nb)?;
            (nn_b[j] == Some(i)).then(|| {
                let z = 0.5 * (a[i].p[2] + b[j].p[2]);
                (((z - params.z_bin_origin_nm) / w).round() as i64, i, j)
            })
        })
        .collect();
    pairs.sort_unstable();

    let mut bins = Vec::new();
    let mut buf = Vec::new();
    for group in pairs.chunk_by(|p, q| p.0 == q.0) {
        if group.len() < params.min_pairs_per_bin {
            continue;
        }
        let eps = |axis: usize| {
            group
                .iter()
                .map(move |&(_, i, j)| a[i].p[axis] - b[j].p[axis])
        };
        let (sigma_x_nm, mean_diff_x_nm, ks_x) = axis_stats(eps(0), &mut buf);
        let (sigma_y_nm, mean_diff_y_nm, ks_y) = axis_stats(eps(1), &mut buf);
        let (sigma_z_nm, mean_diff_z_nm, ks_z) = axis_stats(eps(2), &mut buf);
        let rms_u = |axis: usize| {
            let ss: f64 = group
                .iter()
                .map(|&(_, i, j)| a[i].u[axis].powi(2) + b[j].u[axis].powi(2))
                .sum();
            (ss / (2 * group.len()) as f64).sqrt()
        };
        let ratio =
            |axis: usize| error_ratio_std(group.iter().map(|&(_, i, j)| (&a[i], &b[j])), axis);
        let z_center_nm = params.z_bin_origin_nm + group[0].0 as f64 * w;
        bins.push(PrecisionBin {
            z_center_nm,
            z_min_nm: z_center_nm - 0.5 * w,
            z_max_nm: z_center_nm + 0.5 * w,
            n: group.len(),
            sigma_x_nm,
            sigma_y_nm,
            sigma_z_nm,
            mean_diff_x_nm,
            mean_diff_y_nm,
            mean_diff_z_nm,
            ks_x,
            ks_y,
            ks_z,
            uncertainty_x_nm: rms_u(0),
            uncertainty_y_nm: rms_u(1),
            uncertainty_z_nm: rms_u(2),
            error_ratio_x: ratio(0),
            error_ratio_y: ratio(1),
            error_ratio_z: ratio(2),
        });
    }
    let mean_over_bins = |f: fn(&PrecisionBin) -> f64| {
        if bins.is_empty() {
            f64::NAN
        } else {
            bins.iter().map(f).sum::<f64>() / bins.len() as f64
        }
    };
    let mut out_pairs: Vec<RepeatPair> = pairs
        .iter()
        .map(|&(_, i, j)| RepeatPair {
            a: a[i].index,
            b: b[j].index,
        })
        .collect();
    out_pairs.sort_unstable_by_key(|p| p.a);
    // Pairs in reported bins only.
    let binned: Vec<(&Point, &Point)> = pairs
        .chunk_by(|p, q| p.0 == q.0)
        .filter(|g| g.len() >= params.min_pairs_per_bin)
        .flatten()
        .map(|&(_, i, j)| (&a[i], &b[j]))
        .collect();
    PrecisionReport {
        error_ratio_x: error_ratio_std(binned.iter().copied(), 0),
        error_ratio_y: error_ratio_std(binned.iter().copied(), 1),
        error_ratio_z: error_ratio_std(binned.iter().copied(), 2),
        mean_sigma_x_nm: mean_over_bins(|b| b.sigma_x_nm),
        mean_sigma_y_nm: mean_over_bins(|b| b.sigma_y_nm),
        mean_sigma_z_nm: mean_over_bins(|b| b.sigma_z_nm),
        bins,
        n_a,
        n_b,
        n_pairs: pairs.len(),
        params: *params,
        pairs: out_pairs,
    }
}

/// Experimental precision from two acquisitions `a` and `b` of the same beads (see the module docs).
/// Localisations with non-finite x, y or z are ignored.
///
/// # Errors
/// [`ScoreError::InvalidParameter`] for invalid `params`.
pub fn repeat_precision(
    a: &[Localization],
    b: &[Localization],
    params: &PrecisionParams,
) -> Result<PrecisionReport, ScoreError> {
    params.validate()?;
    let pa = points(a.iter().enumerate(), |f| f);
    let pb = points(b.iter().enumerate(), |f| f);
    Ok(precision_core(&pa, &pb, a.len(), b.len(), params))
}

/// Experimental precision from one table holding both acquisitions interleaved: frames 2k (A) and 2k+1 (B)
/// are repeats of each other. Pairs are only formed within such a frame pair (`params.frames` is ignored);
/// pair indices refer to `locs`, and `n_a` / `n_b` count the even / odd frames.
///
/// # Errors
/// [`ScoreError::InvalidParameter`] for invalid `params`.
pub fn repeat_precision_alternate_frames(
    locs: &[Localization],
    params: &PrecisionParams,
) -> Result<PrecisionReport, ScoreError> {
    params.validate()?;
    let params = PrecisionParams {
        frames: FramePairing::SameFrame,
        ..*params
    };
    let even = |l: &&Localization| l.frame.is_multiple_of(2);
    let pa = points(locs.iter().enumerate().filter(|(_, l)| even(l)), |f| f / 2);
    let pb = points(locs.iter().enumerate().filter(|(_, l)| !even(l)), |f| f / 2);
    let n_a = locs.iter().filter(even).count();
    Ok(precision_core(&pa, &pb, n_a, locs.len() - n_a, &params))
}

impl PrecisionReport {
    /// A human-readable table for the CLI.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "repeat precision: {} pairs from {} (A) and {} (B) localisations; max distance {} nm, z bins {} nm",
            self.n_pairs, self.n_a, self.n_b, self.params.max_distance_nm, self.params.z_bin_nm
        );
        let _ = writeln!(
            s,
            "{:>10} {:>7} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>7} {:>7} {:>7}",
            "z [nm]",
            "n",
            "sx [nm]",
            "sy [nm]",
            "sz [nm]",
            "KS p x",
            "KS p y",
            "KS p z",
            "err/u x",
            "err/u y",
            "err/u z"
        );
        for b in &self.bins {
            let _ = writeln!(
                s,
                "{:>10.0} {:>7} {:>9.2} {:>9.2} {:>9.2} {:>8.3} {:>8.3} {:>8.3} {:>7.2} {:>7.2} {:>7.2}",
                b.z_center_nm,
                b.n,
                b.sigma_x_nm,
                b.sigma_y_nm,
                b.sigma_z_nm,
                b.ks_x.p_value,
                b.ks_y.p_value,
                b.ks_z.p_value,
                b.error_ratio_x,
                b.error_ratio_y,
                b.error_ratio_z
            );
        }
        let _ = writeln!(
            s,
            "mean over {} bins: sx {:.2} nm, sy {:.2} nm, sz {:.2} nm",
            self.bins.len(),
            self.mean_sigma_x_nm,
            self.mean_sigma_y_nm,
            self.mean_sigma_z_nm
        );
        let _ = writeln!(
            s,
            "uncertainty calibration (std of difference / reported uncertainty, 1 = calibrated): \
             x {:.2}, y {:.2}, z {:.2}",
            self.error_ratio_x, self.error_ratio_y, self.error_ratio_z
        );
        s
    }
}
