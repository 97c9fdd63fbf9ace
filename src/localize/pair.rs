//! Pairing the two images of each emitter (thesis §2.7.2) and finding the coarse channel map from beads.
//!
//! In the biplane layout every emitter appears once in each channel. Before its disparity can be measured,
//! the two images have to be matched. The thesis maps one channel onto the other with a coarse affine
//! transform, after which corresponding images lie within about a pixel of each other, and pairs them by a
//! minimum-distance criterion. This module provides both halves:
//!
//! * [`mutual_nearest`] / [`Pairer`]: **mutual nearest neighbours** within a maximum distance. Point `a[i]`
//!   and point `b[j]` are paired iff `b[j]` is the nearest `b` point to `a[i]`, `a[i]` is the nearest `a`
//!   point to `b[j]`, and their distance is `≤ max_distance` (inclusive). Mutual nearness makes the result a
//!   one-to-one matching without any global optimisation, and an isolated point (whose partner is missing)
//!   stays unpaired instead of stealing a neighbour's partner. Nearest neighbours are found with `kiddo`
//!   k-d trees, one per set.
//!   - **Ties:** if a point has several nearest candidates at exactly the same distance, one of them is
//!     chosen deterministically (same input → same output); at most one of the tied candidates can be
//!     paired with it. Which one is an implementation detail.
//!   - Points with a NaN/infinite coordinate are never paired and appear in the unpaired lists.
//!     A NaN or negative `max_distance` pairs nothing; `f64::INFINITY` removes the distance limit.
//!   - `kiddo`'s bucketed tree cannot hold 32 or more points sharing one coordinate value on an axis;
//!     such (pathological) sets are detected and handled by an exact brute-force search instead.
//!   - Output lists are sorted: `pairs` by the `a` index, `unpaired_*` ascending.
//! * [`estimate_affine`]: a **robust registration without prior knowledge**, used by calibration to find
//!   the coarse map `b ≈ A(a)` from bead positions in the two channels. Steps:
//!   1. *Coarse search.* For a grid of rotations `|θ| ≤ max_rotation_deg` and isotropic scales in
//!      `scale_range` (optionally mirrored), every `(a, b)` combination votes for the translation that
//!      would bring `a` onto `b`; the translation of the true pairs forms a sharp peak in this 2D
//!      histogram, spurious combinations a flat floor. The search runs coarse-to-fine: each stage uses at
//!      most 9 values per parameter and a histogram bin just large enough that a half-step error moves no
//!      bead by more than half a bin; the next stage zooms in to ± one step around the winner, until the
//!      bin is `coarse_bin_px`. Votes go to overlapping 2×2-bin blocks so a peak straddling a bin edge is
//!      not split. For dense bead fields only every k-th point votes (at most 256 of `a`, 1024 of `b`),
//!      which keeps the cost bounded (≈0.5 s for 600 beads over 1024² px) without weakening the peak
//!      much. The winning (θ, s, block) gives the initial map, its translation being the mean offset in
//!      the block.
//!   2. *Refinement.* Iterate: map `a` with the current affine, pair by mutual nearest neighbour within the
//!      current radius, estimate the residual scale robustly (`σ̂ = median|r| / 1.1774`, the Rayleigh
//!      median for isotropic Gaussian errors), reject pairs with `|r| > max(outlier_sigma · σ̂, 1e-6 px)`,
//!      refit the affine by least squares on the rest, and shrink the radius to
//!      `max(min_match_radius_px, outlier_sigma · σ̂)`. Stop when the inlier set and radius no longer change.
//!   3. *Acceptance.* Fail with [`PairError::NotEnoughPairs`] unless at least `min_pairs` inliers and a
//!      fraction `min_inlier_fraction` of the smaller set were matched (two unrelated point clouds do not
//!      register by accident).
//!
//! Units: px (channel coordinates, pixel centres at `c + 0.5`), degrees for the rotation option.
//!
//! Allocation: [`Pairer`] keeps its scratch buffers between calls; the two k-d trees are rebuilt per call
//! (`kiddo` trees cannot be cleared in place), i.e. O(n) allocation once per frame, never per point.

use crate::util::geometry::Affine2;
use kiddo::{KdTree, SquaredEuclidean};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// `kiddo::KdTree` bucket size (fixed by the `KdTree<f64, 2>` alias).
const BUCKET: usize = 32;
/// Sentinel for "no neighbour".
const NONE: usize = usize::MAX;
/// Median of the Rayleigh distribution in units of the per-axis σ: `sqrt(2 ln 2)`.
const RAYLEIGH_MEDIAN: f64 = 1.177_410_022_515_474_6;
/// Largest number of grid values per searched parameter in one stage of [`estimate_affine`].
const STAGE_STEPS: usize = 9;
/// Points of `a` used for translation voting in [`estimate_affine`] (every k-th beyond this).
const VOTE_A: usize = 256;
/// Points of `b` used for translation voting in [`estimate_affine`] (every k-th beyond this).
const VOTE_B: usize = 1024;
/// Largest translation histogram (bins) in [`estimate_affine`].
const MAX_BINS: usize = 1 << 20;

/// Errors from [`estimate_affine`].
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum PairError {
    /// One of the point sets has fewer than 3 finite points.
    #[error("point set {set} has only {count} finite points (need at least 3)")]
    TooFewPoints {
        /// Which set ("a" or "b").
        set: &'static str,
        /// Number of finite points in it.
        count: usize,
    },
    /// An option is out of range.
    #[error("invalid option {name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Too few consistent pairs were found to trust the registration.
    #[error("registration found only {found} consistent pairs, need {required}")]
    NotEnoughPairs {
        /// Inlier pairs found.
        found: usize,
        /// Inlier pairs required.
        required: usize,
    },
    /// Coordinates are too large for the translation search.
    #[error("point coordinates are too large for the translation search")]
    OutOfRange,
    /// The matched points do not determine an affine map (all coincident or collinear).
    #[error("matched points are degenerate (coincident or collinear)")]
    Degenerate,
}

/// Result of pairing two point sets: index pairs `(i in a, j in b)` and the indices left over.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pairing {
    /// Paired indices `(index into a, index into b)`, sorted by the `a` index.
    pub pairs: Vec<(usize, usize)>,
    /// Indices into `a` without a partner, ascending.
    pub unpaired_a: Vec<usize>,
    /// Indices into `b` without a partner, ascending.
    pub unpaired_b: Vec<usize>,
}

impl Pairing {
    fn clear(&mut self) {
        self.pairs.clear();
        self.unpaired_a.clear();
        self.unpaired_b.clear();
    }
}

/// Reusable mutual-nearest-neighbour pairer (keeps its scratch buffers between frames).
#[derive(Debug, Default, Clone)]
pub struct Pairer {
    /// Nearest `b` for each `a`: (index or NONE, squared distance).
    nn_a: Vec<(usize, f64)>,
    /// Nearest `a` for each `b`.
    nn_b: Vec<(usize, f64)>,
    /// Sort scratch for the duplicate-coordinate check.
    keys: Vec<f64>,
    /// Paired flags for `b`.
    used_b: Vec<bool>,
}

#[inline]
fn finite(p: &(f64, f64)) -> bool {
    p.0.is_finite() && p.1.is_finite()
}

impl Pairer {
    /// A pairer with empty scratch buffers.
    pub fn new() -> Self {
        Self::default()
    }

    /// Mutual nearest neighbours of `a` and `b` within `max_distance` (px); allocating convenience form
    /// of [`Pairer::pair_into`].
    pub fn pair(&mut self, a: &[(f64, f64)], b: &[(f64, f64)], max_distance: f64) -> Pairing {
        let mut out = Pairing::default();
        self.pair_into(a, b, max_distance, &mut out);
        out
    }

    /// Mutual nearest neighbours of `a` and `b` within `max_distance` (px, inclusive), written into `out`
    /// (cleared first). See the module docs for ties, non-finite points and ordering.
    pub fn pair_into(
        &mut self,
        a: &[(f64, f64)],
        b: &[(f64, f64)],
        max_distance: f64,
        out: &mut Pairing,
    ) {
        out.clear();
        let mut nn_a = std::mem::take(&mut self.nn_a);
        let mut nn_b = std::mem::take(&mut self.nn_b);
        self.nearest_all(a, b, &mut nn_a);
        self.nearest_all(b, a, &mut nn_b);
        let max2 = if max_distance >= 0.0 {
            max_distance * max_distance
        } else {
            -1.0 // NaN or negative: nothing qualifies (squared distances are >= 0)
        };
        self.used_b.clear();
        self.used_b.resize(b.len(), false);
        for (i, &(j, d2)) in nn_a.iter().enumerate() {
            if j != NONE && nn_b[j].0 == i && d2 <= max2 {
                out.pairs.push((i, j));
                self.used_b[j] = true;
            } else {
                out.unpaired_a.push(i);
            }
        }
        out.unpaired_b
            .extend((0..b.len()).filter(|&j| !self.used_b[j]));
        self.nn_a = nn_a;
        self.nn_b = nn_b;
    }

    /// For every query point, the nearest finite target point (index, squared distance) or NONE.
    fn nearest_all(
        &mut self,
        queries: &[(f64, f64)],
        targets: &[(f64, f64)],
        out: &mut Vec<(usize, f64)>,
    ) {
        out.clear();
        let n_finite = targets.iter().filter(|p| finite(p)).count();
        if n_finite == 0 {
            out.resize(queries.len(), (NONE, f64::INFINITY));
            return;
        }
        if self.max_axis_multiplicity(targets) >= BUCKET {
            // kiddo would panic; exact brute force (lowest index wins ties).
            for q in queries {
                let mut best = (NONE, f64::INFINITY);
                if finite(q) {
                    for (j, t) in targets.iter().enumerate() {
                        if finite(t) {
                            let d2 = (q.0 - t.0).powi(2) + (q.1 - t.1).powi(2);
                            if d2 < best.1 {
                                best = (j, d2);
                            }
                        }
                    }
                }
                out.push(best);
            }
            return;
        }
        let mut tree: KdTree<f64, 2> = KdTree::with_capacity(n_finite);
        for (j, t) in targets.iter().enumerate() {
            if finite(t) {
                tree.add(&[t.0, t.1], j as u64);
            }
        }
        for q in queries {
            if !finite(q) {
                out.push((NONE, f64::INFINITY));
                continue;
            }
            let nn = tree.nearest_one::<SquaredEuclidean>(&[q.0, q.1]);
            // kiddo starts from f64::MAX: an overflowing (infinite) distance means "nothing found".
            if nn.distance < f64::MAX {
                out.push((nn.item as usize, nn.distance));
            } else {
                out.push((NONE, f64::INFINITY));
            }
        }
    }

    /// Largest number of finite points sharing one x value or one y value.
    fn max_axis_multiplicity(&mut self, pts: &[(f64, f64)]) -> usize {
        let mut worst = 0;
        for axis in 0..2 {
            self.keys.clear();
            self.keys.extend(pts.iter().filter(|p| finite(p)).map(|p| {
                if axis == 0 {
                    p.0
                } else {
                    p.1
                }
            }));
            self.keys.sort_unstable_by(f64::total_cmp);
            let mut run = 0;
            for k in 0..self.keys.len() {
                // -0.0 and 0.0 compare equal for the tree too.
                if k > 0 && self.keys[k] == self.keys[k - 1] {
                    run += 1;
                } else {
                    run = 1;
                }
                worst = worst.max(run);
            }
        }
        worst
    }
}

/// Mutual nearest neighbours of `a` and `b` within `max_distance` (px, inclusive); see the module docs.
pub fn mutual_nearest(a: &[(f64, f64)], b: &[(f64, f64)], max_distance: f64) -> Pairing {
    Pairer::new().pair(a, b, max_distance)
}

/// Options for [`estimate_affine`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimateOptions {
    /// Largest expected displacement (px, per axis) of the centroid of `a`; `None`: anything the data allow.
    pub max_translation_px: Option<f64>,
    /// Largest rotation searched (degrees, both signs; default 3).
    pub max_rotation_deg: f64,
    /// Range of isotropic scale factors searched (default 0.95–1.05).
    pub scale_range: (f64, f64),
    /// Also search mirrored maps (x flipped), for image splitters that mirror one channel (default false).
    pub allow_mirror: bool,
    /// Translation histogram bin (px) of the coarse search, enlarged automatically for big fields (default 2).
    pub coarse_bin_px: f64,
    /// Smallest pairing radius (px) of the refinement (default 1).
    pub min_match_radius_px: f64,
    /// Outlier cut in units of the robust residual σ (default 4).
    pub outlier_sigma: f64,
    /// Refinement iterations at most (default 50).
    pub max_iterations: usize,
    /// Minimum number of inlier pairs to accept the result (default 8, at least 3).
    pub min_pairs: usize,
    /// Minimum inliers as a fraction of the smaller point set (default 0.2).
    pub min_inlier_fraction: f64,
}

impl Default for EstimateOptions {
    fn default() -> Self {
        Self {
            max_translation_px: None,
            max_rotation_deg: 3.0,
            scale_range: (0.95, 1.05),
            allow_mirror: false,
            coarse_bin_px: 2.0,
            min_match_radius_px: 1.0,
            outlier_sigma: 4.0,
            max_iterations: 50,
            min_pairs: 8,
            min_inlier_fraction: 0.2,
        }
    }
}

impl EstimateOptions {
    fn validate(&self) -> Result<(), PairError> {
        let bad =
            |name: &'static str, reason: String| Err(PairError::InvalidOption { name, reason });
        if let Some(t) = self.max_translation_px {
            if !(t.is_finite() && t >= 0.0) {
                return bad(
                    "max_translation_px",
                    format!("must be finite and >= 0, got {t}"),
                );
            }
        }
        if !(self.max_rotation_deg.is_finite() && (0.0..=45.0).contains(&self.max_rotation_deg)) {
            return bad(
                "max_rotation_deg",
                format!("must be in [0, 45], got {}", self.max_rotation_deg),
            );
        }
        let (lo, hi) = self.scale_range;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= 10.0 * lo) {
            return bad(
                "scale_range",
                format!("need 0 < min <= max <= 10·min, got ({lo}, {hi})"),
            );
        }
        for (name, v) in [
            ("coarse_bin_px", self.coarse_bin_px),
            ("min_match_radius_px", self.min_match_radius_px),
            ("outlier_sigma", self.outlier_sigma),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(name, format!("must be finite and > 0, got {v}"));
            }
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be >= 1".into());
        }
        if !(self.min_inlier_fraction.is_finite()
            && (0.0..=1.0).contains(&self.min_inlier_fraction))
        {
            return bad(
                "min_inlier_fraction",
                format!("must be in [0, 1], got {}", self.min_inlier_fraction),
            );
        }
        Ok(())
    }
}

/// Odd number of grid steps covering `span` so that a step moves a point at radius `r` by ≤ `bin`.
fn grid_steps(span: f64, r: f64, bin: f64) -> usize {
    if span <= 0.0 || r <= 0.0 {
        return 1;
    }
    let n = ((span * r / bin).ceil() as usize + 1).clamp(3, STAGE_STEPS);
    if n.is_multiple_of(2) {
        n + 1
    } else {
        n
    }
}

fn median_in_place(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Robust affine registration `b ≈ A(a)` of two point sets without prior knowledge (px); returns the map
/// and the inlier pairing (indices into the original `a` and `b`; rejected outliers and non-finite points
/// are listed as unpaired). The map is the least-squares affine of the inlier pairs. See the module docs
/// for the method.
///
/// # Errors
/// Invalid options; fewer than 3 finite points in either set; degenerate matches; fewer inliers than
/// `min_pairs` / `min_inlier_fraction` require.
pub fn estimate_affine(
    a: &[(f64, f64)],
    b: &[(f64, f64)],
    opts: &EstimateOptions,
) -> Result<(Affine2, Pairing), PairError> {
    opts.validate()?;
    let ia: Vec<usize> = (0..a.len()).filter(|&i| finite(&a[i])).collect();
    let ib: Vec<usize> = (0..b.len()).filter(|&j| finite(&b[j])).collect();
    if ia.len() < 3 {
        return Err(PairError::TooFewPoints {
            set: "a",
            count: ia.len(),
        });
    }
    if ib.len() < 3 {
        return Err(PairError::TooFewPoints {
            set: "b",
            count: ib.len(),
        });
    }
    let af: Vec<(f64, f64)> = ia.iter().map(|&i| a[i]).collect();
    let bf: Vec<(f64, f64)> = ib.iter().map(|&j| b[j]).collect();

    let (t0, bin) = coarse_search(&af, &bf, opts)?;
    let (t, inliers) = refine(&af, &bf, t0, bin, opts)?;

    let required = opts
        .min_pairs
        .max(3)
        .max((opts.min_inlier_fraction * af.len().min(bf.len()) as f64).ceil() as usize);
    if inliers.len() < required {
        return Err(PairError::NotEnoughPairs {
            found: inliers.len(),
            required,
        });
    }
    let mut pairing = Pairing::default();
    let mut used_a = vec![false; a.len()];
    let mut used_b = vec![false; b.len()];
    for &(i, j) in &inliers {
        pairing.pairs.push((ia[i], ib[j]));
        used_a[ia[i]] = true;
        used_b[ib[j]] = true;
    }
    pairing.pairs.sort_unstable();
    pairing.unpaired_a = (0..a.len()).filter(|&i| !used_a[i]).collect();
    pairing.unpaired_b = (0..b.len()).filter(|&j| !used_b[j]).collect();
    Ok((t, pairing))
}

/// One candidate of the coarse search: votes, mirror sign, rotation (rad), scale, winning block.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    votes: u32,
    mirror: f64,
    theta: f64,
    scale: f64,
    block: (usize, usize),
}

/// Translation-voting machinery of the coarse search (buffers reused across stages).
struct Voter<'p> {
    af: &'p [(f64, f64)],
    bf: &'p [(f64, f64)],
    /// Centroid of `af` (rotation/scale centre).
    c: (f64, f64),
    /// Translation range `[xlo, xhi] × [ylo, yhi]` of the centroid displacement (px).
    range: [f64; 4],
    /// Per block: (stamp of the candidate that last touched it, votes).
    hist: Vec<(u32, u32)>,
    stamp: u32,
    mapped: Vec<(f64, f64)>,
}

impl Voter<'_> {
    fn linear(mirror: f64, theta: f64, scale: f64) -> [[f64; 2]; 2] {
        let (sn, cs) = theta.sin_cos();
        // L = s · R(θ) · diag(mirror, 1)
        [
            [scale * cs * mirror, -scale * sn],
            [scale * sn * mirror, scale * cs],
        ]
    }

    fn map(&self, l: &[[f64; 2]; 2], p: (f64, f64)) -> (f64, f64) {
        let (dx, dy) = (p.0 - self.c.0, p.1 - self.c.1);
        (
            l[0][0] * dx + l[0][1] * dy + self.c.0,
            l[1][0] * dx + l[1][1] * dy + self.c.1,
        )
    }

    /// Histogram size for a bin, or None if too large.
    fn bins(&self, bin: f64) -> Option<(usize, usize)> {
        let [xlo, xhi, ylo, yhi] = self.range;
        let nbx = ((xhi - xlo) / bin).ceil() + 1.0;
        let nby = ((yhi - ylo) / bin).ceil() + 1.0;
        (nbx * nby <= MAX_BINS as f64).then_some((nbx as usize, nby as usize))
    }

    /// Vote over a grid of (mirror, θ, s); returns the best candidate (first one wins ties).
    fn vote(
        &mut self,
        mirrors: &[f64],
        thetas: &[f64],
        scales: &[f64],
        bin: f64,
        (nbx, nby): (usize, usize),
    ) -> Option<Candidate> {
        self.hist.clear();
        self.hist.resize(nbx * nby, (0, 0));
        self.stamp = 0;
        let inv_bin = 1.0 / bin;
        let (xlo, ylo) = (self.range[0], self.range[2]);
        let mut best: Option<Candidate> = None;
        for &mirror in mirrors {
            for &theta in thetas {
                for &scale in scales {
                    let l = Self::linear(mirror, theta, scale);
                    for k in 0..self.af.len() {
                        self.mapped[k] = self.map(&l, self.af[k]);
                    }
                    self.stamp += 1;
                    let stamp = self.stamp;
                    let mut local: (u32, usize, usize) = (0, 0, 0);
                    for q in self.bf {
                        for m in &self.mapped {
                            let fx = (q.0 - m.0 - xlo) * inv_bin;
                            let fy = (q.1 - m.1 - ylo) * inv_bin;
                            if !(fx >= 0.0 && fy >= 0.0 && fx < nbx as f64 && fy < nby as f64) {
                                continue;
                            }
                            let (ix, iy) = (fx as usize, fy as usize);
                            // Overlapping 2×2-bin blocks: block (bx, by) covers bins bx..bx+2.
                            for by in iy.saturating_sub(1)..=iy {
                                for bx in ix.saturating_sub(1)..=ix {
                                    let h = &mut self.hist[by * nbx + bx];
                                    if h.0 != stamp {
                                        *h = (stamp, 0);
                                    }
                                    h.1 += 1;
                                    if h.1 > local.0 {
                                        local = (h.1, bx, by);
                                    }
                                }
                            }
                        }
                    }
                    if best.is_none_or(|b| local.0 > b.votes) {
                        best = Some(Candidate {
                            votes: local.0,
                            mirror,
                            theta,
                            scale,
                            block: (local.1, local.2),
                        });
                    }
                }
            }
        }
        best
    }
}

/// `n` evenly spaced values covering `centre ± half` (just `centre` if `n == 1`).
fn linspace(centre: f64, half: f64, n: usize) -> Vec<f64> {
    if n <= 1 {
        return vec![centre];
    }
    (0..n)
        .map(|k| centre - half + 2.0 * half * k as f64 / (n - 1) as f64)
        .collect()
}

/// Coarse-to-fine search over rotation × scale (× mirror) with translation voting; returns the initial map
/// and the histogram bin of the last stage (px).
///
/// Each stage uses at most [`STAGE_STEPS`] values per parameter, with a bin just large enough that a
/// half-step error moves no bead of `a` by more than half a bin; the next stage zooms in to ± one step
/// around the winner, until the bin reaches `coarse_bin_px`.
fn coarse_search(
    af: &[(f64, f64)],
    bf: &[(f64, f64)],
    opts: &EstimateOptions,
) -> Result<(Affine2, f64), PairError> {
    let n = af.len() as f64;
    let c = af
        .iter()
        .fold((0.0, 0.0), |s, p| (s.0 + p.0 / n, s.1 + p.1 / n));
    let r_max = af
        .iter()
        .map(|p| (p.0 - c.0).hypot(p.1 - c.1))
        .fold(0.0, f64::max);
    if r_max.is_nan() || r_max <= 1e-9 * (1.0 + c.0.abs() + c.1.abs()) {
        return Err(PairError::Degenerate); // all points of `a` coincide
    }
    let (s_lo, s_hi) = opts.scale_range;
    // Translation range of the centroid displacement t' = b − (L(a − c) + c).
    let range = match opts.max_translation_px {
        Some(t) => [-t, t, -t, t],
        None => {
            let reach = s_hi * r_max;
            let mut r = [
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ];
            for p in bf {
                r[0] = r[0].min(p.0 - c.0 - reach);
                r[1] = r[1].max(p.0 - c.0 + reach);
                r[2] = r[2].min(p.1 - c.1 - reach);
                r[3] = r[3].max(p.1 - c.1 + reach);
            }
            r
        }
    };
    if !(range[1] - range[0]).is_finite() || !(range[3] - range[2]).is_finite() {
        return Err(PairError::OutOfRange);
    }
    // Voting uses at most VOTE_A points of `a` and VOTE_B of `b` (every k-th): the true pairs among them
    // still form a peak far above the floor, and the search cost stays bounded for dense bead fields.
    let av: Vec<(f64, f64)> = af
        .iter()
        .step_by(af.len().div_ceil(VOTE_A))
        .copied()
        .collect();
    let bv: Vec<(f64, f64)> = bf
        .iter()
        .step_by(bf.len().div_ceil(VOTE_B))
        .copied()
        .collect();
    let mut voter = Voter {
        af: &av,
        bf: &bv,
        c,
        range,
        hist: Vec::new(),
        stamp: 0,
        mapped: vec![(0.0, 0.0); av.len()],
    };
    let mut mirrors: Vec<f64> = if opts.allow_mirror {
        vec![1.0, -1.0]
    } else {
        vec![1.0]
    };
    let (mut th_c, mut th_half) = (0.0, opts.max_rotation_deg.to_radians());
    let (mut s_c, mut s_half) = (0.5 * (s_lo + s_hi), 0.5 * (s_hi - s_lo));
    let mut result: Option<(Candidate, f64)> = None;
    for _stage in 0..6 {
        let n_rot = grid_steps(2.0 * th_half, r_max, opts.coarse_bin_px);
        let n_scale = grid_steps(2.0 * s_half, r_max, opts.coarse_bin_px);
        let step_rot = if n_rot > 1 {
            2.0 * th_half / (n_rot - 1) as f64
        } else {
            0.0
        };
        let step_scale = if n_scale > 1 {
            2.0 * s_half / (n_scale - 1) as f64
        } else {
            0.0
        };
        let mut bin = opts
            .coarse_bin_px
            .max(step_rot * r_max)
            .max(step_scale * r_max);
        let fine_enough = bin <= opts.coarse_bin_px * (1.0 + 1e-9);
        let mut dims = voter.bins(bin);
        for _ in 0..200 {
            if dims.is_some() {
                break;
            }
            bin *= 1.5;
            dims = voter.bins(bin);
        }
        let Some(dims) = dims else {
            return Err(PairError::OutOfRange);
        };
        let thetas = linspace(th_c, th_half, n_rot);
        let scales = linspace(s_c, s_half, n_scale);
        let Some(best) = voter.vote(&mirrors, &thetas, &scales, bin, dims) else {
            break;
        };
        result = Some((best, bin));
        if fine_enough {
            break;
        }
        mirrors = vec![best.mirror];
        (th_c, th_half) = (best.theta, step_rot);
        (s_c, s_half) = (best.scale, step_scale);
    }
    let Some((best, bin)) = result else {
        return Err(PairError::NotEnoughPairs {
            found: 0,
            required: 3,
        });
    };
    if best.votes < 3 {
        return Err(PairError::NotEnoughPairs {
            found: best.votes as usize,
            required: 3,
        });
    }
    // Mean offset of the combinations in the winning block.
    let l = Voter::linear(best.mirror, best.theta, best.scale);
    let (x0, y0) = (
        range[0] + best.block.0 as f64 * bin,
        range[2] + best.block.1 as f64 * bin,
    );
    let (x1, y1) = (x0 + 2.0 * bin, y0 + 2.0 * bin);
    let (mut sx, mut sy, mut cnt) = (0.0, 0.0, 0usize);
    for p in &av {
        let m = voter.map(&l, *p);
        for q in &bv {
            let (ox, oy) = (q.0 - m.0, q.1 - m.1);
            if ox >= x0 && ox < x1 && oy >= y0 && oy < y1 {
                sx += ox;
                sy += oy;
                cnt += 1;
            }
        }
    }
    let (tx, ty) = if cnt > 0 {
        (sx / cnt as f64, sy / cnt as f64)
    } else {
        (x0 + bin, y0 + bin)
    };
    let affine = Affine2 {
        m: [
            [l[0][0], l[0][1], c.0 + tx - (l[0][0] * c.0 + l[0][1] * c.1)],
            [l[1][0], l[1][1], c.1 + ty - (l[1][0] * c.0 + l[1][1] * c.1)],
        ],
    };
    Ok((affine, bin))
}

/// Iterative pairing + least squares with outlier rejection; returns (map, inlier pairs into af/bf).
fn refine(
    af: &[(f64, f64)],
    bf: &[(f64, f64)],
    t0: Affine2,
    bin: f64,
    opts: &EstimateOptions,
) -> Result<(Affine2, Vec<(usize, usize)>), PairError> {
    let mut t = t0;
    let mut radius = (2.0 * bin).max(opts.min_match_radius_px);
    let mut pairer = Pairer::new();
    let mut pairing = Pairing::default();
    let mut mapped = vec![(0.0, 0.0); af.len()];
    let mut resid: Vec<f64> = Vec::new();
    let mut scratch: Vec<f64> = Vec::new();
    let mut inliers: Vec<(usize, usize)> = Vec::new();
    let mut prev: Vec<(usize, usize)> = Vec::new();
    let mut src: Vec<(f64, f64)> = Vec::new();
    let mut dst: Vec<(f64, f64)> = Vec::new();
    let k = opts.outlier_sigma;
    for _ in 0..opts.max_iterations {
        for (m, p) in mapped.iter_mut().zip(af) {
            *m = t.apply(p.0, p.1);
        }
        pairer.pair_into(&mapped, bf, radius, &mut pairing);
        if pairing.pairs.len() < 3 {
            return Err(PairError::NotEnoughPairs {
                found: pairing.pairs.len(),
                required: opts.min_pairs.max(3),
            });
        }
        resid.clear();
        resid.extend(pairing.pairs.iter().map(|&(i, j)| {
            let (m, q) = (mapped[i], bf[j]);
            (m.0 - q.0).hypot(m.1 - q.1)
        }));
        scratch.clear();
        scratch.extend_from_slice(&resid);
        let sigma = median_in_place(&mut scratch) / RAYLEIGH_MEDIAN;
        // Floor: exact (noise-free) data must not lose pairs to rounding-level residuals.
        let cut = (k * sigma).max(1e-6);
        inliers.clear();
        inliers.extend(
            pairing
                .pairs
                .iter()
                .zip(&resid)
                .filter(|(_, &e)| e <= cut)
                .map(|(p, _)| *p),
        );
        src.clear();
        dst.clear();
        src.extend(inliers.iter().map(|&(i, _)| af[i]));
        dst.extend(inliers.iter().map(|&(_, j)| bf[j]));
        let t_new = Affine2::fit(&src, &dst).ok_or(PairError::Degenerate)?;
        scratch.clear();
        scratch.extend(src.iter().zip(&dst).map(|(p, q)| {
            let m = t_new.apply(p.0, p.1);
            (m.0 - q.0).hypot(m.1 - q.1)
        }));
        let sigma_new = median_in_place(&mut scratch) / RAYLEIGH_MEDIAN;
        let radius_new = (k * sigma_new).min(radius).max(opts.min_match_radius_px);
        let converged = inliers == prev && radius_new == radius;
        t = t_new;
        radius = radius_new;
        std::mem::swap(&mut prev, &mut inliers);
        if converged {
            break;
        }
    }
    Ok((t, prev))
}

#[cfg(test)]
mod tests;
