//! `--method auto`: fiducial-free 3D drift in three stages, with no setting to tune.
//!
//! 1. **Bootstrap** ([`super::rcc`]): redundant cross-correlation of `clamp(n / 1000, 4, 20)` coarse
//!    segments gives the drift to within a few tens of nm.
//! 2. **Refinement, pass 1**: the movie is cut into `clamp(n / 500, …, 400)` segments and each segment's
//!    drift is moved to maximise the overlap of its localisations with every localisation of the *other*
//!    segments, all drift-corrected with the current estimate. A pair (i, j) contributes
//!    `w = exp(−½ Σₐ Δₐ² / sₐ²) / √Πₐ sₐ²` with `sₐ² = σᵢₐ² + σⱼₐ² + bₐ²` per axis a (the Gaussian overlap of the
//!    two localisations' error ellipsoids, broadened by `b`, which anneals from 2 σ to 0 to widen the
//!    basin of attraction); the update is one diagonal Newton step on the sum of `w`. z uses its own σ and
//!    its own (longer) segments, so the axial drift is neither blurred by the lateral weighting nor
//!    starved of data. Neighbours are found in a grid with z scaled by σxy/σz, reused across iterations
//!    (`refine.rs`); for dense data a fixed random subset of about 20 neighbours per localisation serves
//!    as the reference, and at most 1000 localisations per segment (evenly spaced) vote in pass 1.
//! 3. **Segment lengths from the data, pass 2**: with `ρ` localisations per frame, the harmonic-mean
//!    variance `σ²` per axis and the drift's rms curvature `κ` measured on the pass-1 trajectory, a
//!    segment of `L` frames has a statistical error `≈ 2σ² / (ρL)` and an averaging bias `≈ κL² / 24`; the
//!    length minimising their sum, `L = (288 σ² / (ρ κ²))^{1/5}`, is chosen for x, y and (as a multiple) for
//!    z, with at least 30 localisations per segment and at most an eighth of the movie. Pass 2 refines
//!    with those segments. The trajectory is a cubic Hermite curve through the segment nodes (at the
//!    segments' centres), extrapolated linearly beyond the first and last, and anchored so `d(0) = 0`.
//!
//! Localisations whose uncertainty exceeds 3× the median (per axis) do not take part but are corrected.
//! Missing uncertainty columns are replaced by 10 nm laterally and 50 nm axially, with a warning.
//! Without z information (constant z) the axial drift is not estimated (0).

use serde::{Deserialize, Serialize};

use super::fiducial::{fiducial_drift, FiducialParams};
use super::precision::split_half;
use super::rcc::rcc;
use super::refine::{refine, Segments};
use super::{check_rows, Drift, DriftError};
use crate::io::table::Localization;

/// Fewest localisations the fiducial-free methods accept.
const MIN_LOCALIZATIONS: usize = 200;
/// Most localisations per segment that vote in pass 1 (it only needs the drift's shape for the
/// segment-length choice and a start for pass 2, which uses every localisation).
const PASS1_CAP: usize = 1000;
/// Fewest localisations per refinement segment.
const MIN_SEGMENT_LOCS: f64 = 30.0;

/// How the drift is estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum DriftMethod {
    /// Cross-correlation bootstrap, then precision-weighted 3D overlap refinement with segment lengths
    /// from the data (module docs).
    #[default]
    Auto,
    /// The cross-correlation bootstrap alone (coarse segments, interpolated).
    Rcc,
    /// Emitters present in most frames (beads) tracked through the movie.
    Fiducial,
}

/// Parameters of [`estimate`]; the defaults need no tuning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftParams {
    /// The method.
    pub method: DriftMethod,
    /// Largest drift between two coarse segments that the bootstrap searches (nm).
    pub max_shift_nm: f64,
    /// Lateral segment length (frames) instead of the data-driven choice.
    pub segment_frames: Option<usize>,
    /// Largest acceptable drift precision, lateral and axial (nm): a worse estimate is an error.
    pub max_precision_nm: [f64; 2],
    /// Fiducial method settings.
    pub fiducial: FiducialParams,
}

impl Default for DriftParams {
    fn default() -> Self {
        Self {
            method: DriftMethod::Auto,
            max_shift_nm: 1000.0,
            segment_frames: None,
            max_precision_nm: [10.0, 40.0],
            fiducial: FiducialParams::default(),
        }
    }
}

/// What the estimator chose and saw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct DriftChoices {
    /// Localisations used for the estimate (the rest are corrected but do not vote).
    pub n_used: usize,
    /// Localisations left out (uncertainty beyond 3× the median).
    pub n_excluded: usize,
    /// Frames of the movie.
    pub n_frames: usize,
    /// Localisations per frame.
    pub localizations_per_frame: f64,
    /// Median lateral and axial uncertainty (nm).
    pub median_uncertainty_nm: [f64; 2],
    /// Whether the axial drift was estimated.
    pub z_estimated: bool,
    /// Coarse segments of the bootstrap, and how many of their pairs were correlated / kept.
    pub coarse_segments: usize,
    /// Coarse pairs (correlated, kept).
    pub coarse_pairs: (usize, usize),
    /// Segment length of pass 1 (frames).
    pub pass1_segment_frames: usize,
    /// rms curvature of the pass-1 drift per axis (nm / frame²).
    pub curvature_nm_per_frame2: [f64; 3],
    /// Lateral segment length of the final pass (frames).
    pub segment_frames_xy: usize,
    /// Axial segment length of the final pass (frames).
    pub segment_frames_z: usize,
    /// Refinement iterations (pass 1, pass 2).
    pub iterations: (usize, usize),
    /// Fraction of the final lateral segments without any matched neighbour.
    pub unsupported_fraction: f64,
    /// Fiducials tracked (fiducial method).
    pub fiducials: usize,
}

/// A drift estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct DriftEstimate {
    /// The trajectory, relative to frame 0.
    pub drift: Drift,
    /// The method used.
    pub method: DriftMethod,
    /// The drift's own precision per axis (nm), from independent halves of the data.
    pub precision_nm: [f64; 3],
    /// What was chosen from the data.
    pub choices: DriftChoices,
    /// Notes for the user (assumed uncertainties, …).
    pub warnings: Vec<String>,
}

impl DriftEstimate {
    /// The run's report as JSON: method, precision per axis (nm), drift range (nm), frames, what was
    /// chosen from the data, warnings (the trajectory itself is not included).
    pub fn report(&self) -> serde_json::Value {
        serde_json::json!({
            "method": self.method,
            "precision_nm": {"x": self.precision_nm[0], "y": self.precision_nm[1], "z": self.precision_nm[2]},
            "drift_range_nm": self.drift.range_nm(),
            "n_frames": self.drift.n_frames(),
            "choices": self.choices,
            "warnings": self.warnings,
        })
    }
}

/// The localisations that vote, sorted by frame, with per-axis uncertainties.
pub(super) struct Cloud {
    /// 0-based frame, ascending.
    pub frame: Vec<u32>,
    /// Measured x, y, z (nm).
    pub pos: Vec<[f64; 3]>,
    /// Uncertainties x, y, z (nm).
    pub sig: Vec<[f64; 3]>,
    /// Frames of the movie.
    pub n_frames: usize,
    /// Whether z carries information.
    pub use_z: bool,
    /// Scale of z in the neighbour search (σxy / σz medians; 0 without z).
    pub kz: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let m = v.len() / 2;
    *v.select_nth_unstable_by(m, f64::total_cmp).1
}

fn positive(v: f64) -> Option<f64> {
    (v.is_finite() && v > 0.0).then_some(v)
}

impl Cloud {
    /// The voting localisations of `rows` and the number of frames; warnings about assumed values.
    pub(super) fn from_rows(
        rows: &[Localization],
        warnings: &mut Vec<String>,
    ) -> Result<(Self, usize), DriftError> {
        let n_frames = check_rows(rows)?;
        let lat: Vec<Option<f64>> = rows
            .iter()
            .map(|r| {
                positive(r.uncertainty_x_nm)
                    .zip(positive(r.uncertainty_y_nm))
                    .map(|(a, b)| (a * a + b * b).sqrt() / std::f64::consts::SQRT_2)
                    .or_else(|| positive(r.uncertainty_xy_nm))
            })
            .collect();
        let med_lat = median(lat.iter().flatten().copied().collect());
        let med_lat = if med_lat.is_finite() {
            med_lat
        } else {
            warnings
                .push("no lateral uncertainty column: 10 nm assumed for every localisation".into());
            10.0
        };
        let (zlo, zhi) = rows
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), r| {
                (a.min(r.z_nm), b.max(r.z_nm))
            });
        let use_z = zhi > zlo;
        let med_z = median(
            rows.iter()
                .filter_map(|r| positive(r.uncertainty_z_nm))
                .collect(),
        );
        let med_z = if med_z.is_finite() {
            med_z
        } else {
            if use_z {
                warnings.push(
                    "no axial uncertainty column: 50 nm assumed for every localisation".into(),
                );
            }
            50.0
        };
        if !use_z {
            warnings.push("z is constant (2D data): the axial drift is not estimated".into());
        }
        let mut idx: Vec<usize> = (0..rows.len())
            .filter(|&i| {
                let r = &rows[i];
                let l = lat[i].unwrap_or(med_lat);
                let z = positive(r.uncertainty_z_nm).unwrap_or(med_z);
                l <= 3.0 * med_lat && (!use_z || z <= 3.0 * med_z)
            })
            .collect();
        idx.sort_by_key(|&i| rows[i].frame);
        let pos = idx
            .iter()
            .map(|&i| [rows[i].x_nm, rows[i].y_nm, rows[i].z_nm])
            .collect();
        let sig = idx
            .iter()
            .map(|&i| {
                let r = &rows[i];
                let l = lat[i].unwrap_or(med_lat);
                [
                    positive(r.uncertainty_x_nm).unwrap_or(l),
                    positive(r.uncertainty_y_nm).unwrap_or(l),
                    positive(r.uncertainty_z_nm).unwrap_or(med_z),
                ]
            })
            .collect();
        let cloud = Cloud {
            frame: idx.iter().map(|&i| rows[i].frame).collect(),
            pos,
            sig,
            n_frames,
            use_z,
            kz: if use_z { med_lat / med_z } else { 0.0 },
        };
        Ok((cloud, n_frames))
    }

    /// Number of localisations.
    pub(super) fn len(&self) -> usize {
        self.frame.len()
    }

    /// The localisations `i` for which `keep(i)` holds (same frames, settings).
    pub(super) fn subset(&self, keep: impl Fn(usize) -> bool) -> Cloud {
        let idx: Vec<usize> = (0..self.len()).filter(|&i| keep(i)).collect();
        Cloud {
            frame: idx.iter().map(|&i| self.frame[i]).collect(),
            pos: idx.iter().map(|&i| self.pos[i]).collect(),
            sig: idx.iter().map(|&i| self.sig[i]).collect(),
            n_frames: self.n_frames,
            use_z: self.use_z,
            kz: self.kz,
        }
    }

    /// Index ranges of consecutive segments of `len` frames (segment k = frames `[kL, (k+1)L)`).
    pub(super) fn seg_ranges(&self, len: usize) -> Vec<(usize, usize)> {
        let len = len.max(1);
        let n = self.n_frames.div_ceil(len);
        (0..n)
            .map(|k| {
                let a = self.frame.partition_point(|&f| (f as usize) < k * len);
                let b = self
                    .frame
                    .partition_point(|&f| (f as usize) < (k + 1) * len);
                (a, b)
            })
            .collect()
    }

    /// Median lateral (x) and axial uncertainty (nm).
    pub(super) fn median_sigma(&self) -> [f64; 2] {
        [
            median(self.sig.iter().map(|s| s[0]).collect()),
            median(self.sig.iter().map(|s| s[2]).collect()),
        ]
    }

    /// Harmonic-mean variance per axis, `1 / mean(1/σ²)` (nm²).
    fn harmonic_var(&self) -> [f64; 3] {
        let n = self.len().max(1) as f64;
        std::array::from_fn(|a| n / self.sig.iter().map(|s| 1.0 / (s[a] * s[a])).sum::<f64>())
    }
}

/// Cubic Hermite curve through the finite `(centre, node)` points, evaluated at frames `0..n_frames`,
/// linear beyond the ends.
pub(super) fn curve(centres: &[f64], nodes: &[f64], n_frames: usize) -> Vec<f64> {
    let pts: Vec<(f64, f64)> = centres
        .iter()
        .zip(nodes)
        .filter(|(c, v)| c.is_finite() && v.is_finite())
        .map(|(&c, &v)| (c, v))
        .collect();
    match pts.len() {
        0 => return vec![0.0; n_frames],
        1 => return vec![pts[0].1; n_frames],
        _ => {}
    }
    let n = pts.len();
    let slope = |a: usize, b: usize| (pts[b].1 - pts[a].1) / (pts[b].0 - pts[a].0).max(1e-9);
    let m: Vec<f64> = (0..n)
        .map(|k| {
            if k == 0 {
                slope(0, 1)
            } else if k == n - 1 {
                slope(n - 2, n - 1)
            } else {
                slope(k - 1, k + 1)
            }
        })
        .collect();
    let mut out = Vec::with_capacity(n_frames);
    let mut k = 0;
    for f in 0..n_frames {
        let t = f as f64;
        if t <= pts[0].0 {
            out.push(pts[0].1 + m[0] * (t - pts[0].0));
            continue;
        }
        if t >= pts[n - 1].0 {
            out.push(pts[n - 1].1 + m[n - 1] * (t - pts[n - 1].0));
            continue;
        }
        while pts[k + 1].0 < t {
            k += 1;
        }
        let (t0, t1) = (pts[k].0, pts[k + 1].0);
        let h = t1 - t0;
        let u = (t - t0) / h;
        let (u2, u3) = (u * u, u * u * u);
        out.push(
            (2.0 * u3 - 3.0 * u2 + 1.0) * pts[k].1
                + (u3 - 2.0 * u2 + u) * h * m[k]
                + (-2.0 * u3 + 3.0 * u2) * pts[k + 1].1
                + (u3 - u2) * h * m[k + 1],
        );
    }
    out
}

/// rms second derivative per axis (nm/frame²) of `drift` sampled every `h` frames, less the part
/// expected from noise of variance `noise_var` (nm²) per sample.
fn curvature(drift: &Drift, h: usize, noise_var: [f64; 3]) -> [f64; 3] {
    let h = h.max(1);
    std::array::from_fn(|a| {
        let v = [&drift.dx_nm, &drift.dy_nm, &drift.dz_nm][a];
        let s: Vec<f64> = v.iter().step_by(h).copied().collect();
        if s.len() < 3 {
            return 0.0;
        }
        let hf = h as f64;
        let ms = s
            .windows(3)
            .map(|w| ((w[0] - 2.0 * w[1] + w[2]) / (hf * hf)).powi(2))
            .sum::<f64>()
            / (s.len() - 2) as f64;
        (ms - 6.0 * noise_var[a] / hf.powi(4)).max(0.0).sqrt()
    })
}

/// The bootstrap drift: coarse cross-correlation, interpolated.
fn bootstrap(
    c: &Cloud,
    n_c: usize,
    max_shift_nm: f64,
) -> Result<(Drift, (usize, usize)), DriftError> {
    let coarse = rcc(c, n_c, max_shift_nm)?;
    let d = Drift {
        dx_nm: curve(&coarse.centres, &coarse.nodes[0], c.n_frames),
        dy_nm: curve(&coarse.centres, &coarse.nodes[1], c.n_frames),
        dz_nm: curve(&coarse.centres, &coarse.nodes[2], c.n_frames),
    };
    Ok((d, coarse.pairs))
}

/// Estimates the drift of `rows` (module docs; [`DriftMethod::Fiducial`] in `fiducial.rs`).
///
/// # Errors
/// [`DriftError::Empty`], [`DriftError::OneFrame`], [`DriftError::NonFinite`] for unusable tables;
/// [`DriftError::TooSparse`] when the data cannot support an estimate within `max_precision_nm`;
/// [`DriftError::NoFiducials`] for the fiducial method without fiducials.
pub fn estimate(rows: &[Localization], p: &DriftParams) -> Result<DriftEstimate, DriftError> {
    if !(p.max_shift_nm.is_finite() && p.max_shift_nm > 0.0) {
        return Err(DriftError::InvalidParameter {
            name: "max_shift_nm",
            reason: format!("must be > 0, got {}", p.max_shift_nm),
        });
    }
    if p.method == DriftMethod::Fiducial {
        return fiducial_drift(rows, &p.fiducial);
    }
    let mut warnings = Vec::new();
    let (c, n_frames) = Cloud::from_rows(rows, &mut warnings)?;
    let n = c.len();
    if n < MIN_LOCALIZATIONS {
        return Err(DriftError::TooSparse(format!(
            "{n} usable localisations; at least {MIN_LOCALIZATIONS} are needed"
        )));
    }
    let rho = n as f64 / n_frames as f64;
    let med = c.median_sigma();
    let mut ch = DriftChoices {
        n_used: n,
        n_excluded: rows.len() - n,
        n_frames,
        localizations_per_frame: rho,
        median_uncertainty_nm: med,
        z_estimated: c.use_z,
        ..DriftChoices::default()
    };
    let n_c = (n / 1000).clamp(4, 20).min(n_frames / 2).max(2);
    ch.coarse_segments = n_c;
    let (mut drift, pairs) = bootstrap(&c, n_c, p.max_shift_nm)?;
    ch.coarse_pairs = pairs;

    if p.method == DriftMethod::Rcc {
        let precision = split_half(&c, |h| bootstrap(h, n_c, p.max_shift_nm).map(|r| r.0))?;
        drift.anchor_first();
        return finish(drift, DriftMethod::Rcc, precision, ch, warnings, p);
    }

    let sig = med[0];
    let n1 = (n / 500).clamp(n_c, 400).min(n_frames);
    let len1 = n_frames.div_ceil(n1);
    ch.pass1_segment_frames = len1;
    let pass1 = refine(
        &c,
        &mut drift,
        &Segments {
            len: len1,
            zf: 1,
            cap: PASS1_CAP,
        },
        &[2.0 * sig, sig, 0.5 * sig, 0.0],
        10,
    );

    let var = c.harmonic_var();
    let locs1 = (rho * len1 as f64).min(PASS1_CAP as f64).max(1.0);
    let h = (n_frames / 16).max(2 * len1);
    let kappa = curvature(&drift, h, std::array::from_fn(|a| 2.0 * var[a] / locs1));
    ch.curvature_nm_per_frame2 = kappa;
    let l_min = (MIN_SEGMENT_LOCS / rho).ceil().max(1.0);
    let l_max = (n_frames as f64 / 8.0).max(l_min);
    let optimal = |v: f64, k: f64| {
        let l = (288.0 * v / (rho * k.max(1e-12).powi(2))).powf(0.2);
        l.clamp(l_min, l_max)
    };
    let k_xy = ((kappa[0].powi(2) + kappa[1].powi(2)) / 2.0).sqrt();
    let len_xy = p
        .segment_frames
        .unwrap_or_else(|| optimal((var[0] + var[1]) / 2.0, k_xy).round() as usize)
        .max(1);
    let zf = if c.use_z {
        (optimal(var[2], kappa[2]) / len_xy as f64).round().max(1.0) as usize
    } else {
        1
    };
    ch.segment_frames_xy = len_xy;
    ch.segment_frames_z = len_xy * zf;
    let seg = Segments {
        len: len_xy,
        zf,
        cap: usize::MAX,
    };
    let pass2 = refine(&c, &mut drift, &seg, &[0.5 * sig, 0.0], 12);
    ch.iterations = (pass1.iterations, pass2.iterations);
    ch.unsupported_fraction = pass2.unsupported_fraction;
    if pass2.unsupported_fraction > 0.25 {
        return Err(DriftError::TooSparse(format!(
            "{:.0} % of the {len_xy}-frame segments have no localisation near another segment's",
            100.0 * pass2.unsupported_fraction
        )));
    }
    let start = drift.clone();
    let precision = split_half(&c, |half| {
        let mut d = start.clone();
        refine(half, &mut d, &seg, &[0.0], 10);
        Ok(d)
    })?;
    drift.anchor_first();
    finish(drift, DriftMethod::Auto, precision, ch, warnings, p)
}

/// Checks the precision against the limits and assembles the estimate.
fn finish(
    drift: Drift,
    method: DriftMethod,
    precision_nm: [f64; 3],
    choices: DriftChoices,
    warnings: Vec<String>,
    p: &DriftParams,
) -> Result<DriftEstimate, DriftError> {
    let lat = precision_nm[0].max(precision_nm[1]);
    if !(lat <= p.max_precision_nm[0] && precision_nm[2] <= p.max_precision_nm[1]) {
        return Err(DriftError::TooSparse(format!(
            "the drift's precision from two independent halves of the data is {:.1} / {:.1} / {:.1} nm \
             (x / y / z), beyond the limit of {} nm lateral, {} nm axial",
            precision_nm[0], precision_nm[1], precision_nm[2], p.max_precision_nm[0], p.max_precision_nm[1]
        )));
    }
    Ok(DriftEstimate {
        drift,
        method,
        precision_nm,
        choices,
        warnings,
    })
}
