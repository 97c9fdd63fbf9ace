//! The pixel grid of a fit window and the fitter's reusable buffers: pixel-centre coordinates in row-major
//! order, Jacobian planes padded to whole lanes, and the separable Gaussian factors of small windows.

use super::fastmath;
use super::single::SingleScratch;

/// Pixel-centre coordinates of a `width × height` window in row-major order, with per-parameter planes
/// padded to `stride` (a multiple of [`PixelGrid::LANES`]) so the accumulation loops need no remainder.
#[derive(Debug, Clone, Default)]
pub struct PixelGrid {
    width: usize,
    height: usize,
    stride: usize,
    x: Vec<f64>,
    y: Vec<f64>,
    cols: Vec<u32>,
    rows: Vec<u32>,
}

impl PixelGrid {
    /// Padding granularity of the Jacobian planes (values).
    pub const LANES: usize = 8;

    /// The grid of a `width × height` window: pixel `i = r·width + c` has centre `(c + 0.5, r + 0.5)` px.
    pub fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        let stride = n.div_ceil(Self::LANES) * Self::LANES;
        let mut x = Vec::with_capacity(n);
        let mut y = Vec::with_capacity(n);
        let mut cols = Vec::with_capacity(n);
        let mut rows = Vec::with_capacity(n);
        for r in 0..height {
            for c in 0..width {
                x.push(c as f64 + 0.5);
                y.push(r as f64 + 0.5);
                cols.push(c as u32);
                rows.push(r as u32);
            }
        }
        Self {
            width,
            height,
            stride,
            x,
            y,
            cols,
            rows,
        }
    }

    /// Window width (px, columns).
    pub fn width(&self) -> usize {
        self.width
    }

    /// Window height (px, rows).
    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of pixels `width · height`.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True if the window has no pixels.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Length of one Jacobian plane (≥ `len()`, multiple of [`PixelGrid::LANES`]).
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Pixel-centre x of every pixel, row-major (px).
    pub fn x(&self) -> &[f64] {
        &self.x
    }

    /// Pixel-centre y of every pixel, row-major (px).
    pub fn y(&self) -> &[f64] {
        &self.y
    }

    /// Column index of every pixel, row-major (for separable kernels; truncated to `u32`).
    pub fn cols(&self) -> &[u32] {
        &self.cols
    }

    /// Row index of every pixel, row-major (for separable kernels; truncated to `u32`).
    pub fn rows(&self) -> &[u32] {
        &self.rows
    }
}

/// Largest window side (px) for which the separable Gaussian kernels are used (stack tables).
pub(crate) const SEPARABLE_MAX: usize = 64;

/// Column and row factors `exp(−hx·(x − x0)²)`, `exp(−hy·(y − y0)²)` of a separable Gaussian for a grid
/// whose sides are at most [`SEPARABLE_MAX`] px, else `None`.
#[inline(always)]
pub(crate) fn separable_exps(
    grid: &PixelGrid,
    x0: f64,
    y0: f64,
    hx: f64,
    hy: f64,
) -> Option<([f64; SEPARABLE_MAX], [f64; SEPARABLE_MAX])> {
    let (w, h) = (grid.width(), grid.height());
    if w > SEPARABLE_MAX || h > SEPARABLE_MAX {
        return None;
    }
    let mut ex = [0.0; SEPARABLE_MAX];
    let mut ey = [0.0; SEPARABLE_MAX];
    for (c, e) in ex[..w].iter_mut().enumerate() {
        let dx = c as f64 + 0.5 - x0;
        *e = fastmath::exp(-hx * dx * dx);
    }
    for (r, e) in ey[..h].iter_mut().enumerate() {
        let dy = r as f64 + 0.5 - y0;
        *e = fastmath::exp(-hy * dy * dy);
    }
    Some((ex, ey))
}

/// Reusable buffers of a [`Fitter`](super::Fitter): pixel grid, data, model values, weights, residuals, the
/// Jacobian planes and a second set of planes for the standard errors. Sized on the first window of a given
/// shape; fitting further windows of that shape allocates nothing.
#[derive(Debug, Clone, Default)]
pub struct FitScratch {
    pub(super) grid: PixelGrid,
    pub(super) data: Vec<f64>,
    pub(super) values: Vec<f64>,
    pub(super) weight: Vec<f64>,
    pub(super) resid: Vec<f64>,
    pub(super) jac: Vec<f64>,
    pub(super) aux: Vec<f64>,
    /// Buffers of the single-precision kernels.
    pub(super) single: SingleScratch,
}

impl FitScratch {
    /// Empty scratch; buffers are sized on first use.
    pub fn new() -> Self {
        Self::default()
    }

    /// Make the buffers fit a `width × height` window and an `n_params`-parameter model.
    pub(super) fn prepare(&mut self, width: usize, height: usize, n_params: usize) {
        if self.grid.width() != width || self.grid.height() != height || self.grid.is_empty() {
            self.grid = PixelGrid::new(width, height);
            let stride = self.grid.stride();
            // Zero-filled: the padding past width·height must stay 0 in data, weights and residuals.
            self.data = vec![0.0; stride];
            self.values = vec![0.0; stride];
            self.weight = vec![0.0; stride];
            self.resid = vec![0.0; stride];
            self.jac = vec![0.0; stride * n_params];
            self.aux = vec![0.0; stride * n_params];
        } else if self.jac.len() != self.grid.stride() * n_params {
            self.jac = vec![0.0; self.grid.stride() * n_params];
            self.aux = vec![0.0; self.grid.stride() * n_params];
        }
    }
}

/// Split a Jacobian buffer into its `K` planes of `stride` values, each trimmed to its first `n` entries.
///
/// # Panics
/// If `jac.len() < K · stride` or `n > stride`.
#[inline(always)]
pub(crate) fn planes<T, const K: usize>(jac: &mut [T], stride: usize, n: usize) -> [&mut [T]; K] {
    assert!(
        jac.len() >= K * stride && n <= stride,
        "Jacobian buffer too short"
    );
    let mut it = jac.chunks_exact_mut(stride);
    std::array::from_fn(|_| {
        let plane: &mut [T] = it.next().unwrap_or_default();
        &mut plane[..n]
    })
}
