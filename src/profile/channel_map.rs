//! Channel registration: piecewise-affine maps between the two biplane channels (thesis §4.2, Fig. 4.6).
//!
//! The two halves of the detector do not see the sample through exactly the same optics, so the image of a
//! bead in one channel is not simply a translated copy of its image in the other: besides a global affine
//! part (shift, rotation, magnification, shear) there is a smooth, field-dependent residual distortion.
//! Because the depth estimate of CKM is a *disparity* between the two channels, every non-depth-induced
//! misregistration goes straight into z; global maps (affine, projective) were found inadequate in the
//! thesis and a **piecewise linear** transform was used instead.
//!
//! [`PiecewiseAffine`] implements that transform:
//!
//! * the fiducial (bead) positions in the **source** channel are triangulated (Delaunay, via `spade`);
//! * every triangle gets its own affine map, which takes its three source vertices *exactly* onto their
//!   three destination positions. Inside a triangle the map is therefore the barycentric interpolation of
//!   the vertex displacements; it is continuous across shared edges and exact at every fiducial;
//! * a global least-squares [`Affine2`] fitted to all fiducials is the fallback for points outside the
//!   triangulated region (the convex hull, minus the dropped slivers below). [`MappedPoint::inside`] tells
//!   the caller which of the two was used.
//!
//! ## Degenerate input
//!
//! * Fewer than three distinct points, or all points collinear: [`RegisterError`].
//! * **Duplicates:** source points closer than [`PiecewiseOptions::merge_distance`] are merged into one
//!   control point at their mean source and mean destination position (the global affine still sees every
//!   original point).
//! * **Slivers:** the Delaunay triangulation of scattered points has long, thin triangles along its convex
//!   hull. Their affine maps are ill-conditioned (a small localisation error of a vertex becomes a large
//!   error of the local Jacobian). Triangles on the boundary whose shape quality
//!   `q = 4√3·area / (l₀² + l₁² + l₂²)` (1 for an equilateral triangle, 0 for a degenerate one) is below
//!   [`PiecewiseOptions::min_hull_quality`] are removed; removal is repeated on the new boundary until
//!   every boundary triangle passes. The region they covered falls back to the global affine
//!   (`inside == false`). Triangles with a numerically zero area (`q < 1e-12`) are removed wherever they
//!   are.
//!
//! ## Point location
//!
//! [`PiecewiseAffine::apply`] is called once per localisation, so point location is a uniform grid of
//! buckets over the bounding box of the triangles (about one triangle per cell), built at fit time; a query
//! hashes to its cell and tests the few triangles listed there with barycentric coordinates. Nothing is
//! allocated per query. A second grid over the destination-space triangles serves
//! [`PiecewiseAffine::inverse_apply`].
//!
//! ## Storage
//!
//! The map serialises (serde) as its control points, the kept triangles (vertex indices) and the global
//! affine (`{"src": [[x, y], ..], "dst": [..], "triangles": [[i, j, k], ..], "global": {"m": ..}}`); the
//! per-triangle maps and the lookup grids are rebuilt on load ([`PiecewiseAffine::from_parts`]) and stored
//! data that do not describe a valid map are rejected with an error.
//!
//! ## Validation
//!
//! [`PiecewiseAffine::leave_one_out_residuals`] refits the map without each fiducial in turn and reports
//! the error at the left-out fiducial — an honest estimate of the registration error at a point that is not
//! a control point. Fiducials on the hull (where the left-out map would extrapolate with the affine) are
//! reported as `None`; [`summarize_loo`] condenses the result. The same is available for the global affine
//! alone ([`PiecewiseAffine::affine_leave_one_out_residuals`]), which shows whether the piecewise map is
//! needed at all.
//!
//! Units: the maps are unit-agnostic; CKM uses channel coordinates in px (pixel centres at `c + 0.5`).

use crate::util::geometry::Affine2;
use serde::{Deserialize, Serialize};
use spade::{DelaunayTriangulation, HasPosition, Point2, Triangulation};
use thiserror::Error;

/// Errors from fitting or loading a channel map.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum RegisterError {
    /// Source and destination point lists have different lengths.
    #[error("source and destination point lists differ in length ({src} vs {dst})")]
    LengthMismatch {
        /// Number of source points.
        src: usize,
        /// Number of destination points.
        dst: usize,
    },
    /// Fewer than three distinct control points.
    #[error("need at least 3 distinct control points, got {0}")]
    TooFewPoints(usize),
    /// A control point has a NaN or infinite coordinate.
    #[error("control point {index} has a non-finite coordinate")]
    NonFinite {
        /// Index of the offending point.
        index: usize,
    },
    /// All control points are collinear, so no 2D map is determined.
    #[error("control points are collinear; a 2D map is not determined")]
    Collinear,
    /// The Delaunay triangulation rejected a coordinate (too large or too small in magnitude).
    #[error("triangulation failed: {0}")]
    Triangulation(String),
    /// A smooth map could not be fitted (degenerate geometry or malformed stored map).
    #[error("smooth map: {0}")]
    Smooth(String),
    /// No usable triangle is left after removing degenerate hull triangles.
    #[error("no usable triangle left after removing degenerate hull triangles")]
    NoTriangles,
    /// An option is out of range.
    #[error("invalid option {name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Stored parts (e.g. from a calibration profile) do not describe a valid map.
    #[error("invalid stored channel map: {0}")]
    InvalidParts(String),
}

/// Options for [`PiecewiseAffine::fit_with`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PiecewiseOptions {
    /// Boundary triangles with shape quality `4√3·area/Σl²` below this (0–1) are removed (default 0.05).
    pub min_hull_quality: f64,
    /// Source points closer than this (same unit as the points) are merged into one (default 1e-6).
    pub merge_distance: f64,
}

impl Default for PiecewiseOptions {
    fn default() -> Self {
        Self {
            min_hull_quality: 0.05,
            merge_distance: 1e-6,
        }
    }
}

impl PiecewiseOptions {
    fn validate(&self) -> Result<(), RegisterError> {
        if !(self.min_hull_quality.is_finite() && (0.0..1.0).contains(&self.min_hull_quality)) {
            return Err(RegisterError::InvalidOption {
                name: "min_hull_quality",
                reason: format!("must be in [0, 1), got {}", self.min_hull_quality),
            });
        }
        if !(self.merge_distance.is_finite() && self.merge_distance >= 0.0) {
            return Err(RegisterError::InvalidOption {
                name: "merge_distance",
                reason: format!("must be finite and >= 0, got {}", self.merge_distance),
            });
        }
        Ok(())
    }
}

/// A mapped point: destination coordinates and whether a triangle (not the affine fallback) was used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MappedPoint {
    /// Mapped x (same unit as the control points).
    pub x: f64,
    /// Mapped y (same unit as the control points).
    pub y: f64,
    /// True if the point fell inside a triangle; false if the global affine fallback was used.
    pub inside: bool,
}

/// The stored form of a [`PiecewiseAffine`] (what serde reads and writes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiecewiseParts {
    /// Control points in the source channel (after merging duplicates).
    pub src: Vec<(f64, f64)>,
    /// Matching control points in the destination channel.
    pub dst: Vec<(f64, f64)>,
    /// Kept triangles, as indices into `src`/`dst`.
    pub triangles: Vec<[u32; 3]>,
    /// Global least-squares affine used outside the triangles.
    pub global: Affine2,
}

/// Per-triangle precomputed maps.
#[derive(Debug, Clone, Copy)]
struct TriMap {
    /// Source point → barycentric (λ₁, λ₂).
    src_bary: Affine2,
    /// Source point → destination point (exact at the three vertices).
    fwd: Affine2,
    /// Destination point → barycentric, if the destination triangle is not degenerate.
    dst_bary: Option<Affine2>,
    /// Destination point → source point, if invertible.
    inv: Option<Affine2>,
}

/// Tolerance on barycentric coordinates for the point-in-triangle test.
const BARY_EPS: f64 = 1e-10;
/// Triangles below this shape quality are numerically degenerate and always removed.
const DEGENERATE_QUALITY: f64 = 1e-12;

#[inline]
fn bary_inside(b: &Affine2, x: f64, y: f64) -> bool {
    let (l1, l2) = b.apply(x, y);
    l1 >= -BARY_EPS && l2 >= -BARY_EPS && l1 + l2 <= 1.0 + BARY_EPS
}

/// Uniform grid of buckets listing the triangles whose bounding box overlaps each cell.
#[derive(Debug, Clone, Default)]
struct TriGrid {
    x0: f64,
    y0: f64,
    inv_cw: f64,
    inv_ch: f64,
    nx: usize,
    ny: usize,
    /// CSR offsets, `nx·ny + 1` entries.
    start: Vec<u32>,
    /// Triangle ids, cell by cell.
    items: Vec<u32>,
}

impl TriGrid {
    /// Build from per-triangle bounding boxes `[xmin, ymin, xmax, ymax]` (`None` = not indexed).
    fn build(bboxes: &[Option<[f64; 4]>]) -> Self {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        let mut count = 0usize;
        for b in bboxes.iter().flatten() {
            lo[0] = lo[0].min(b[0]);
            lo[1] = lo[1].min(b[1]);
            hi[0] = hi[0].max(b[2]);
            hi[1] = hi[1].max(b[3]);
            count += 1;
        }
        if count == 0 {
            return Self::default();
        }
        let w = (hi[0] - lo[0]).max(f64::MIN_POSITIVE);
        let h = (hi[1] - lo[1]).max(f64::MIN_POSITIVE);
        let cell = (w * h / count as f64).sqrt().max(f64::MIN_POSITIVE);
        let nx = ((w / cell).ceil() as usize).clamp(1, 1024);
        let ny = ((h / cell).ceil() as usize).clamp(1, 1024);
        let mut g = Self {
            x0: lo[0],
            y0: lo[1],
            inv_cw: nx as f64 / w,
            inv_ch: ny as f64 / h,
            nx,
            ny,
            start: vec![0; nx * ny + 1],
            items: Vec::new(),
        };
        // Counting pass, prefix sum, fill pass.
        for b in bboxes.iter().flatten() {
            let (cx0, cy0, cx1, cy1) = g.cell_range(b);
            for cy in cy0..=cy1 {
                for cx in cx0..=cx1 {
                    g.start[cy * nx + cx + 1] += 1;
                }
            }
        }
        for k in 1..g.start.len() {
            g.start[k] += g.start[k - 1];
        }
        let total = g.start[nx * ny] as usize;
        g.items = vec![0; total];
        let mut fill: Vec<u32> = g.start[..nx * ny].to_vec();
        for (t, b) in bboxes.iter().enumerate() {
            if let Some(b) = b {
                let (cx0, cy0, cx1, cy1) = g.cell_range(b);
                for cy in cy0..=cy1 {
                    for cx in cx0..=cx1 {
                        let c = cy * nx + cx;
                        g.items[fill[c] as usize] = t as u32;
                        fill[c] += 1;
                    }
                }
            }
        }
        g
    }

    fn cell_of(&self, v: f64, origin: f64, inv: f64, n: usize) -> usize {
        let f = ((v - origin) * inv).floor();
        if f <= 0.0 {
            0
        } else if f >= (n - 1) as f64 {
            n - 1
        } else {
            f as usize
        }
    }

    fn cell_range(&self, b: &[f64; 4]) -> (usize, usize, usize, usize) {
        (
            self.cell_of(b[0], self.x0, self.inv_cw, self.nx),
            self.cell_of(b[1], self.y0, self.inv_ch, self.ny),
            self.cell_of(b[2], self.x0, self.inv_cw, self.nx),
            self.cell_of(b[3], self.y0, self.inv_ch, self.ny),
        )
    }

    /// Triangles that may contain `(x, y)` (empty outside the grid or for NaN input).
    #[inline]
    fn candidates(&self, x: f64, y: f64) -> &[u32] {
        if self.nx == 0 {
            return &[];
        }
        let fx = (x - self.x0) * self.inv_cw;
        let fy = (y - self.y0) * self.inv_ch;
        let tol = 1e-9;
        if !(fx >= -tol && fx <= self.nx as f64 + tol && fy >= -tol && fy <= self.ny as f64 + tol) {
            return &[];
        }
        let cx = self.cell_of(x, self.x0, self.inv_cw, self.nx);
        let cy = self.cell_of(y, self.y0, self.inv_ch, self.ny);
        let c = cy * self.nx + cx;
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

/// A piecewise-affine channel map: Delaunay triangles of source fiducials, one exact affine per triangle,
/// global least-squares affine outside (see the module docs).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "PiecewiseParts", into = "PiecewiseParts")]
pub struct PiecewiseAffine {
    src: Vec<(f64, f64)>,
    dst: Vec<(f64, f64)>,
    triangles: Vec<[u32; 3]>,
    global: Affine2,
    maps: Vec<TriMap>,
    src_grid: TriGrid,
    dst_grid: TriGrid,
}

impl From<PiecewiseAffine> for PiecewiseParts {
    fn from(p: PiecewiseAffine) -> Self {
        p.to_parts()
    }
}

impl TryFrom<PiecewiseParts> for PiecewiseAffine {
    type Error = RegisterError;
    fn try_from(parts: PiecewiseParts) -> Result<Self, RegisterError> {
        Self::from_parts(parts)
    }
}

/// Spade vertex carrying the index of the control point it came from.
#[derive(Debug, Clone, Copy)]
struct Vtx {
    p: Point2<f64>,
    idx: u32,
}

impl HasPosition for Vtx {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.p
    }
}

fn check_inputs(src: &[(f64, f64)], dst: &[(f64, f64)]) -> Result<(), RegisterError> {
    if src.len() != dst.len() {
        return Err(RegisterError::LengthMismatch {
            src: src.len(),
            dst: dst.len(),
        });
    }
    for (i, (s, d)) in src.iter().zip(dst).enumerate() {
        if !(s.0.is_finite() && s.1.is_finite() && d.0.is_finite() && d.1.is_finite()) {
            return Err(RegisterError::NonFinite { index: i });
        }
    }
    if src.len() > u32::MAX as usize {
        return Err(RegisterError::InvalidOption {
            name: "src",
            reason: "too many control points".into(),
        });
    }
    Ok(())
}

/// A list of 2D points.
type Points = Vec<(f64, f64)>;

/// Merge source points closer than `tol` (clusters linked by such distances); returns the merged (src,
/// dst) lists with mean positions, in order of each cluster's lowest original index.
fn merge_duplicates(src: &[(f64, f64)], dst: &[(f64, f64)], tol: f64) -> (Points, Points) {
    let n = src.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| src[a].0.total_cmp(&src[b].0).then(a.cmp(&b)));
    // rep[i] = lowest index within tol of point i (always <= i, so the chains below terminate).
    let mut rep: Vec<usize> = (0..n).collect();
    let tol2 = tol * tol;
    let near = |i: usize, o: usize| {
        let (dx, dy) = (src[i].0 - src[o].0, src[i].1 - src[o].1);
        dx * dx + dy * dy <= tol2
    };
    for (k, &i) in order.iter().enumerate() {
        let left = order[..k]
            .iter()
            .rev()
            .take_while(|&&o| src[i].0 - src[o].0 <= tol);
        let right = order[k + 1..]
            .iter()
            .take_while(|&&o| src[o].0 - src[i].0 <= tol);
        rep[i] = left
            .chain(right)
            .copied()
            .filter(|&o| o < i && near(i, o))
            .min()
            .unwrap_or(i);
    }
    // Resolve chains so that every point maps to a self-representative.
    for i in 0..n {
        let mut r = rep[i];
        while rep[r] != r {
            r = rep[r];
        }
        rep[i] = r;
    }
    let mut slot = vec![usize::MAX; n];
    let mut acc: Vec<[f64; 5]> = Vec::new();
    for i in 0..n {
        let r = rep[i];
        if slot[r] == usize::MAX {
            slot[r] = acc.len();
            acc.push([0.0; 5]);
        }
        let a = &mut acc[slot[r]];
        a[0] += src[i].0;
        a[1] += src[i].1;
        a[2] += dst[i].0;
        a[3] += dst[i].1;
        a[4] += 1.0;
    }
    let ms = acc.iter().map(|a| (a[0] / a[4], a[1] / a[4])).collect();
    let md = acc.iter().map(|a| (a[2] / a[4], a[3] / a[4])).collect();
    (ms, md)
}

/// True if a shape quality is numerically degenerate (or NaN from overflowing coordinates).
fn degenerate(q: f64) -> bool {
    q.is_nan() || q < DEGENERATE_QUALITY
}

/// Shape quality `4√3·area / (l₀² + l₁² + l₂²)`: 1 for equilateral, 0 for degenerate.
fn quality(p: [(f64, f64); 3]) -> f64 {
    let area2 =
        ((p[1].0 - p[0].0) * (p[2].1 - p[0].1) - (p[2].0 - p[0].0) * (p[1].1 - p[0].1)).abs();
    let l2 = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2);
    let s = l2(p[0], p[1]) + l2(p[1], p[2]) + l2(p[2], p[0]);
    if s > 0.0 {
        2.0 * 3f64.sqrt() * area2 / s
    } else {
        0.0
    }
}

/// The affine map taking barycentric (λ₁, λ₂) to the point `p0 + λ₁(p1−p0) + λ₂(p2−p0)`.
fn from_bary(p: [(f64, f64); 3]) -> Affine2 {
    Affine2 {
        m: [
            [p[1].0 - p[0].0, p[2].0 - p[0].0, p[0].0],
            [p[1].1 - p[0].1, p[2].1 - p[0].1, p[0].1],
        ],
    }
}

fn bbox(p: [(f64, f64); 3]) -> [f64; 4] {
    [
        p[0].0.min(p[1].0).min(p[2].0),
        p[0].1.min(p[1].1).min(p[2].1),
        p[0].0.max(p[1].0).max(p[2].0),
        p[0].1.max(p[1].1).max(p[2].1),
    ]
}

/// Remove numerically degenerate triangles everywhere and low-quality triangles from the boundary
/// (repeatedly); returns the kept triangles in their original order.
fn peel(src: &[(f64, f64)], tris: &[[u32; 3]], min_q: f64) -> Vec<[u32; 3]> {
    let nt = tris.len();
    let corners = |t: &[u32; 3]| [src[t[0] as usize], src[t[1] as usize], src[t[2] as usize]];
    let q: Vec<f64> = tris.iter().map(|t| quality(corners(t))).collect();
    // Edge adjacency via sorting (edge key, triangle, edge slot).
    let mut edges: Vec<(u64, u32, u8)> = Vec::with_capacity(3 * nt);
    for (t, v) in tris.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (v[k], v[(k + 1) % 3]);
            let key = ((a.min(b) as u64) << 32) | a.max(b) as u64;
            edges.push((key, t as u32, k as u8));
        }
    }
    edges.sort_unstable();
    let mut nb: Vec<[Option<u32>; 3]> = vec![[None; 3]; nt];
    let mut k = 0;
    while k < edges.len() {
        let mut e = k + 1;
        while e < edges.len() && edges[e].0 == edges[k].0 {
            e += 1;
        }
        if e - k == 2 {
            let (t0, s0) = (edges[k].1, edges[k].2);
            let (t1, s1) = (edges[k + 1].1, edges[k + 1].2);
            nb[t0 as usize][s0 as usize] = Some(t1);
            nb[t1 as usize][s1 as usize] = Some(t0);
        }
        k = e;
    }
    let mut kept = vec![true; nt];
    let mut peeled = vec![false; nt];
    for t in 0..nt {
        if degenerate(q[t]) {
            kept[t] = false;
        }
    }
    // A triangle is on the boundary if an edge has no neighbour or its neighbour was peeled (holes left
    // by numerically degenerate interior triangles do not count as boundary).
    let on_boundary =
        |t: usize, peeled: &[bool]| nb[t].iter().any(|n| n.is_none_or(|n| peeled[n as usize]));
    let mut stack: Vec<usize> = (0..nt)
        .filter(|&t| nb[t].iter().any(|n| n.is_none()))
        .collect();
    stack.reverse();
    while let Some(t) = stack.pop() {
        if !kept[t] || q[t] >= min_q || !on_boundary(t, &peeled) {
            continue;
        }
        kept[t] = false;
        peeled[t] = true;
        for n in nb[t].iter().flatten() {
            if kept[*n as usize] {
                stack.push(*n as usize);
            }
        }
    }
    tris.iter()
        .zip(&kept)
        .filter(|(_, &k)| k)
        .map(|(t, _)| *t)
        .collect()
}

impl PiecewiseAffine {
    /// Fit with default [`PiecewiseOptions`]: `src[i]` (source channel) maps exactly onto `dst[i]`.
    ///
    /// # Errors
    /// Length mismatch, non-finite coordinates, fewer than 3 distinct points, collinear points, or no
    /// triangle left after removing slivers.
    pub fn fit(src: &[(f64, f64)], dst: &[(f64, f64)]) -> Result<Self, RegisterError> {
        Self::fit_with(src, dst, &PiecewiseOptions::default())
    }

    /// Fit with explicit options (see [`PiecewiseAffine::fit`] and the module docs).
    ///
    /// # Errors
    /// As [`PiecewiseAffine::fit`], plus out-of-range options.
    pub fn fit_with(
        src: &[(f64, f64)],
        dst: &[(f64, f64)],
        opts: &PiecewiseOptions,
    ) -> Result<Self, RegisterError> {
        opts.validate()?;
        check_inputs(src, dst)?;
        let (msrc, mdst) = merge_duplicates(src, dst, opts.merge_distance);
        if msrc.len() < 3 {
            return Err(RegisterError::TooFewPoints(msrc.len()));
        }
        let global = Affine2::fit(src, dst).ok_or(RegisterError::Collinear)?;
        let verts: Vec<Vtx> = msrc
            .iter()
            .enumerate()
            .map(|(i, p)| Vtx {
                p: Point2::new(p.0, p.1),
                idx: i as u32,
            })
            .collect();
        let dt: DelaunayTriangulation<Vtx> = DelaunayTriangulation::bulk_load(verts)
            .map_err(|e| RegisterError::Triangulation(e.to_string()))?;
        let mut tris: Vec<[u32; 3]> = dt
            .inner_faces()
            .map(|f| {
                let v = f.vertices();
                [v[0].data().idx, v[1].data().idx, v[2].data().idx]
            })
            .collect();
        if tris.is_empty() {
            return Err(RegisterError::Collinear);
        }
        // Deterministic order independent of spade's internal layout.
        for t in tris.iter_mut() {
            let m = (0..3).min_by_key(|&k| t[k]).unwrap_or(0);
            t.rotate_left(m);
        }
        tris.sort_unstable();
        let kept = peel(&msrc, &tris, opts.min_hull_quality);
        if kept.is_empty() {
            return Err(RegisterError::NoTriangles);
        }
        Self::from_parts(PiecewiseParts {
            src: msrc,
            dst: mdst,
            triangles: kept,
            global,
        })
    }

    /// Rebuild a map from its stored parts (validates them; rebuilds the triangle maps and lookup grids).
    ///
    /// # Errors
    /// [`RegisterError::InvalidParts`] if lengths differ, coordinates are not finite, an index is out of
    /// range, a source triangle is degenerate, there are no triangles, or the global affine is not finite.
    pub fn from_parts(parts: PiecewiseParts) -> Result<Self, RegisterError> {
        let PiecewiseParts {
            src,
            dst,
            triangles,
            global,
        } = parts;
        let bad = |s: String| Err(RegisterError::InvalidParts(s));
        if src.len() != dst.len() {
            return bad(format!("src has {} points, dst {}", src.len(), dst.len()));
        }
        if src
            .iter()
            .chain(&dst)
            .any(|p| !(p.0.is_finite() && p.1.is_finite()))
        {
            return bad("non-finite control point".into());
        }
        if global.m.iter().flatten().any(|v| !v.is_finite()) {
            return bad("non-finite global affine".into());
        }
        if triangles.is_empty() {
            return bad("no triangles".into());
        }
        let n = src.len();
        let mut maps = Vec::with_capacity(triangles.len());
        let mut sb = Vec::with_capacity(triangles.len());
        let mut db = Vec::with_capacity(triangles.len());
        for (k, t) in triangles.iter().enumerate() {
            if t.iter().any(|&i| i as usize >= n) {
                return bad(format!("triangle {k} has a vertex index out of range"));
            }
            let s = [src[t[0] as usize], src[t[1] as usize], src[t[2] as usize]];
            let d = [dst[t[0] as usize], dst[t[1] as usize], dst[t[2] as usize]];
            if degenerate(quality(s)) {
                return bad(format!("triangle {k} is degenerate in the source channel"));
            }
            let es = from_bary(s);
            let ed = from_bary(d);
            let Some(src_bary) = es.inverse() else {
                return bad(format!("triangle {k} is degenerate in the source channel"));
            };
            let fwd = ed.compose(&src_bary);
            let dst_bary = if !degenerate(quality(d)) {
                ed.inverse()
            } else {
                None
            };
            let inv = dst_bary.map(|b| es.compose(&b));
            sb.push(Some(bbox(s)));
            db.push(dst_bary.map(|_| bbox(d)));
            maps.push(TriMap {
                src_bary,
                fwd,
                dst_bary,
                inv,
            });
        }
        Ok(Self {
            src_grid: TriGrid::build(&sb),
            dst_grid: TriGrid::build(&db),
            src,
            dst,
            triangles,
            global,
            maps,
        })
    }

    /// The stored form (control points, kept triangles, global affine).
    pub fn to_parts(&self) -> PiecewiseParts {
        PiecewiseParts {
            src: self.src.clone(),
            dst: self.dst.clone(),
            triangles: self.triangles.clone(),
            global: self.global,
        }
    }

    #[inline]
    fn locate(&self, x: f64, y: f64) -> Option<&TriMap> {
        self.src_grid
            .candidates(x, y)
            .iter()
            .map(|&t| &self.maps[t as usize])
            .find(|m| bary_inside(&m.src_bary, x, y))
    }

    /// Map a source-channel point to the destination channel (triangle map inside, global affine outside).
    #[inline]
    pub fn apply(&self, x: f64, y: f64) -> MappedPoint {
        match self.locate(x, y) {
            Some(m) => {
                let (u, v) = m.fwd.apply(x, y);
                MappedPoint {
                    x: u,
                    y: v,
                    inside: true,
                }
            }
            None => {
                let (u, v) = self.global.apply(x, y);
                MappedPoint {
                    x: u,
                    y: v,
                    inside: false,
                }
            }
        }
    }

    /// Local linear part `[[∂x'/∂x, ∂x'/∂y], [∂y'/∂x, ∂y'/∂y]]` of the map at a source point.
    pub fn jacobian(&self, x: f64, y: f64) -> [[f64; 2]; 2] {
        let a = self.locate(x, y).map_or(&self.global, |m| &m.fwd);
        [[a.m[0][0], a.m[0][1]], [a.m[1][0], a.m[1][1]]]
    }

    /// The global least-squares affine (the fallback outside the triangles).
    pub fn global(&self) -> &Affine2 {
        &self.global
    }

    /// Map a destination-channel point back to the source channel: the destination triangle containing it
    /// is found and its map inverted (`inside == true`); outside, the inverse global affine is used.
    /// Where the map folds (destination triangles overlap) the first triangle in storage order wins.
    /// `None` only if the point is outside every triangle and the global affine is singular.
    pub fn inverse_apply(&self, x: f64, y: f64) -> Option<MappedPoint> {
        for &t in self.dst_grid.candidates(x, y) {
            let m = &self.maps[t as usize];
            if let (Some(b), Some(inv)) = (&m.dst_bary, &m.inv) {
                if bary_inside(b, x, y) {
                    let (u, v) = inv.apply(x, y);
                    return Some(MappedPoint {
                        x: u,
                        y: v,
                        inside: true,
                    });
                }
            }
        }
        let (u, v) = self.global.inverse()?.apply(x, y);
        Some(MappedPoint {
            x: u,
            y: v,
            inside: false,
        })
    }

    /// Control points in the source channel (after merging duplicates).
    pub fn control_src(&self) -> &[(f64, f64)] {
        &self.src
    }

    /// Control points in the destination channel (after merging duplicates).
    pub fn control_dst(&self) -> &[(f64, f64)] {
        &self.dst
    }

    /// Kept triangles as indices into [`PiecewiseAffine::control_src`].
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// Leave-one-out errors of the piecewise map with default options: entry i is
    /// `|T₋ᵢ(src[i]) − dst[i]|` for the map `T₋ᵢ` fitted without point i (same unit as the points), or
    /// `None` if `T₋ᵢ` would use the affine fallback at `src[i]` (hull point) or cannot be fitted.
    ///
    /// # Errors
    /// As [`PiecewiseAffine::fit`] for the full point set.
    pub fn leave_one_out_residuals(
        src: &[(f64, f64)],
        dst: &[(f64, f64)],
    ) -> Result<Vec<Option<f64>>, RegisterError> {
        Self::leave_one_out_residuals_with(src, dst, &PiecewiseOptions::default())
    }

    /// [`PiecewiseAffine::leave_one_out_residuals`] with explicit options.
    ///
    /// # Errors
    /// As [`PiecewiseAffine::fit_with`] for the full point set.
    pub fn leave_one_out_residuals_with(
        src: &[(f64, f64)],
        dst: &[(f64, f64)],
        opts: &PiecewiseOptions,
    ) -> Result<Vec<Option<f64>>, RegisterError> {
        Self::fit_with(src, dst, opts)?;
        let n = src.len();
        let mut s = Vec::with_capacity(n);
        let mut d = Vec::with_capacity(n);
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            s.clear();
            d.clear();
            s.extend(
                src.iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, p)| *p),
            );
            d.extend(
                dst.iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, p)| *p),
            );
            out.push(match Self::fit_with(&s, &d, opts) {
                Ok(m) => {
                    let p = m.apply(src[i].0, src[i].1);
                    p.inside.then(|| (p.x - dst[i].0).hypot(p.y - dst[i].1))
                }
                Err(_) => None,
            });
        }
        Ok(out)
    }

    /// Leave-one-out errors of the global least-squares affine alone: entry i is `|A₋ᵢ(src[i]) − dst[i]|`,
    /// `None` if the other points do not determine an affine.
    ///
    /// # Errors
    /// Length mismatch, non-finite coordinates, fewer than 3 points or collinear points.
    pub fn affine_leave_one_out_residuals(
        src: &[(f64, f64)],
        dst: &[(f64, f64)],
    ) -> Result<Vec<Option<f64>>, RegisterError> {
        check_inputs(src, dst)?;
        if src.len() < 3 {
            return Err(RegisterError::TooFewPoints(src.len()));
        }
        Affine2::fit(src, dst).ok_or(RegisterError::Collinear)?;
        let n = src.len();
        let mut s = Vec::with_capacity(n);
        let mut d = Vec::with_capacity(n);
        Ok((0..n)
            .map(|i| {
                s.clear();
                d.clear();
                s.extend(
                    src.iter()
                        .enumerate()
                        .filter(|(j, _)| *j != i)
                        .map(|(_, p)| *p),
                );
                d.extend(
                    dst.iter()
                        .enumerate()
                        .filter(|(j, _)| *j != i)
                        .map(|(_, p)| *p),
                );
                Affine2::fit(&s, &d).map(|a| {
                    let (x, y) = a.apply(src[i].0, src[i].1);
                    (x - dst[i].0).hypot(y - dst[i].1)
                })
            })
            .collect())
    }
}

/// Summary of leave-one-out residuals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LooSummary {
    /// Number of points with a residual.
    pub evaluated: usize,
    /// Root-mean-square residual over evaluated points (same unit as the points; NaN if none).
    pub rms: f64,
    /// Largest residual (NaN if none).
    pub max: f64,
    /// Indices of points without a residual (hull points / extrapolation).
    pub extrapolated: Vec<usize>,
}

/// Condense leave-one-out residuals into rms, max and the list of points reported as `None`.
pub fn summarize_loo(residuals: &[Option<f64>]) -> LooSummary {
    let mut sum2 = 0.0;
    let mut max = f64::NAN;
    let mut evaluated = 0;
    let mut extrapolated = Vec::new();
    for (i, r) in residuals.iter().enumerate() {
        match r {
            Some(e) => {
                sum2 += e * e;
                max = if max.is_nan() { *e } else { max.max(*e) };
                evaluated += 1;
            }
            None => extrapolated.push(i),
        }
    }
    LooSummary {
        evaluated,
        rms: if evaluated > 0 {
            (sum2 / evaluated as f64).sqrt()
        } else {
            f64::NAN
        },
        max,
        extrapolated,
    }
}

#[cfg(test)]
mod tests;
